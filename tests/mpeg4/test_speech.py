"""Phonemes -> visemes in four alphabets, coarticulation (continuous, overlapping), ARKit weights,
and the lip-sync measures."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.errors import FaceRegError
from facereg.io.speech import SILENCE, TimedPhoneme, espeak_available
from facereg.mpeg4.speech import (ARKIT_VISEMES, arkit_key, arkit_weights, audio_envelope, frame_times,
                                  lipsync_correlation, phoneme_visemes, step_viseme_weights, viseme_fap_values,
                                  viseme_timing_errors, viseme_weights)


def _timeline(symbols, durations):
    out, t = [], 0.0
    for symbol, duration in zip(symbols, durations):
        out.append(TimedPhoneme(symbol, t, t + duration))
        t += duration
    return out


#: "a moon" -> sil, vowel, m, u:, n, sil (with a /t/ before the rounded vowel: "a tune")
AMOON = _timeline([SILENCE, "AH0", "M", "UW1", "N", SILENCE], [0.2, 0.12, 0.08, 0.2, 0.1, 0.3])
ATUNE = _timeline([SILENCE, "AH0", "T", "UW1", "N", SILENCE], [0.2, 0.12, 0.08, 0.2, 0.1, 0.3])


def test_the_four_alphabets_give_the_same_visemes():
    arpabet = phoneme_visemes(["B", "AA1", "M", "IY0", "SH", "UW1", "F"])
    ipa = phoneme_visemes(["b", "ɑː", "m", "iː", "ʃ", "uː", "f"])
    sampa = phoneme_visemes(["b", "A:", "m", "i:", "S", "u:", "f"])
    espeak = phoneme_visemes(["b", "aa", "m", "i:", "S", "u:", "f"], alphabet="espeak")
    assert arpabet.tolist() == [1, 10, 1, 12, 6, 14, 2]
    assert ipa.tolist() == sampa.tolist() == espeak.tolist() == arpabet.tolist()
    # IPA stress marks and MFA's dental/aspiration diacritics are ignored; espeak's variants fold
    assert phoneme_visemes(["ˈtʰ", "ɪ", "n̪"]).tolist() == [4, 12, 8]
    assert phoneme_visemes(["a#", "0", "oU", "r-", "@L"], alphabet="espeak").tolist() == [11, 13, 13, 9, 8]


def test_unknown_phoneme_is_one_line_naming_file_and_time():
    with pytest.raises(FaceRegError) as error:
        phoneme_visemes([TimedPhoneme("QQ", 0.5, 0.6)], alphabet="sampa", source="take.csv")
    assert str(error.value).startswith("take.csv: unknown sampa phoneme 'QQ' at 0.500 s; use ARPAbet")
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("group", ["opening", "shape"])
def test_coarticulation_is_continuous_and_sums_to_one(group):
    fine = np.arange(0.0, 1.0, 0.001)
    weights = viseme_weights(AMOON, fine, group=group)
    assert np.allclose(weights.sum(axis=1), 1.0)
    # no steps: within 1 ms no viseme weight changes by more than 5 % (a cross-fade without ramp jumps 100 %)
    assert np.abs(np.diff(weights, axis=0)).max() < 0.05
    steps = step_viseme_weights(AMOON, fine, transition_s=0.0)
    assert np.abs(np.diff(steps, axis=0)).max() == pytest.approx(1.0)


def test_ramps_overlap_and_lips_close_for_the_bilabial():
    fine = np.arange(0.0, 1.0, 0.001)
    weights = viseme_weights(AMOON, fine)
    m = AMOON[2]
    centre = int(round((m.start_s + m.end_s) / 2 * 1000))
    assert weights[centre, 1] > 0.85                       # p b m dominate: the lips close
    # lip rounding (the "shape" group) anticipates the rounded vowel: /uw/ is already rising before
    # its acoustic start, and more during a weak /t/ than during the strong /m/
    weights = viseme_weights(AMOON, fine, group="shape")
    tune = viseme_weights(ATUNE, fine, group="shape")
    t = ATUNE[2]
    t_centre = int(round((t.start_s + t.end_s) / 2 * 1000))
    assert tune[t_centre, 14] > 0.2 and tune[t_centre, 14] > 2 * weights[centre, 14]
    # and several visemes are active at once around every transition (overlapping ramps)
    boundary = int(round(t.end_s * 1000))
    assert (tune[boundary] > 0.1).sum() >= 2
    step = step_viseme_weights(ATUNE, fine)
    assert step[t_centre, 14] == 0.0                       # the cross-fade has no look-ahead


def test_timing_errors_are_small_for_coarticulation_and_measure_a_shift():
    fine = np.arange(0.0, 1.0, 0.001)
    weights = viseme_weights(AMOON, fine)
    errors = viseme_timing_errors(AMOON, weights, fine)
    assert len(errors.centre_ms) == 4 and np.abs(errors.centre_ms).max() < 20
    shifted = viseme_weights(AMOON, fine - 0.05)          # the mouth 50 ms late
    late = viseme_timing_errors(AMOON, shifted, fine)
    assert np.allclose(late.centre_ms - errors.centre_ms, 50, atol=2)


def test_fap_values_follow_the_viseme_recipes_per_group():
    weights = np.zeros((2, 15))
    weights[0, 10] = 1.0
    weights[1, 10] = weights[1, 1] = 0.5
    values = viseme_fap_values(weights, intensity=1.0)
    assert values[0, 2] == 600.0                           # A: opens the jaw (FAP 3) by its recipe
    assert values[1, 2] == 300.0
    rounded = np.zeros((2, 15))
    rounded[:, 14] = 1.0
    mixed = viseme_fap_values({"opening": weights, "shape": rounded}, intensity=1.0)
    assert mixed[0, 2] == 600.0 and mixed[0, 16] == 350.0  # jaw from "opening", protrusion (FAP 17) from "shape"


def test_arkit_weights_match_names_in_both_spellings_and_leave_others_at_zero():
    names = ["eyeBlink_L", "jawOpen", "mouthSmileLeft", "MouthSmileRight", "mouthPucker"]
    assert arkit_key("mouthSmileLeft") == arkit_key("mouthSmile_L") == arkit_key("MouthSmile_L")
    weights = np.zeros((3, 15))
    weights[0, 0] = weights[1, 12] = weights[2, 14] = 1.0
    morph = arkit_weights(weights, names)
    assert np.all(morph[:, 0] == 0) and np.all(morph[0] == 0)
    assert morph[1, 2] == morph[1, 3] == ARKIT_VISEMES[12]["mouthSmile_L"]
    assert morph[2, 4] == ARKIT_VISEMES[14]["mouthPucker"] and morph[2, 1] == ARKIT_VISEMES[14]["jawOpen"]
    with pytest.raises(FaceRegError, match="rig.glb: no ARKit jawOpen morph target among 2 targets"):
        arkit_weights(weights, ["eyeBlink_L", "browDown_L"], source="rig.glb")


def test_envelope_and_correlation_find_a_known_lag():
    rate, fps = 8000, 50
    t = np.arange(0, 3, 1 / rate)
    loudness = 0.5 + 0.5 * np.sin(2 * np.pi * 2.0 * t)
    audio = loudness * np.sin(2 * np.pi * 300 * t)
    times = frame_times(3.0, fps)
    envelope = audio_envelope(audio, rate, times)
    opening = 0.5 + 0.5 * np.sin(2 * np.pi * 2.0 * (times - 0.06))     # mouth 60 ms late
    at_zero, best, lag = lipsync_correlation(opening, envelope, frame_rate=fps)
    assert best > 0.95 and lag == pytest.approx(0.06) and at_zero < best


def test_funnel_closes_with_the_jaw_for_a_consonant_while_pucker_spreads_through_it():
    """mouthFunnel rounds the lips open, so it follows the opening dominance: between two /uw/ the
    jaw rises for a /t/ and the funnel closes with it; mouthPucker (rounding without aperture)
    follows the weaker shape dominance of the /t/ and carries on through it."""
    utu = _timeline([SILENCE, "UW1", "T", "UW1", SILENCE], [0.2, 0.2, 0.08, 0.2, 0.2])
    fine = np.arange(0.0, 0.88, 0.001)
    weights = {group: viseme_weights(utu, fine, group=group) for group in ("opening", "shape")}
    morph = arkit_weights(weights, ["jawOpen", "mouthFunnel", "mouthPucker"])
    t_centre, vowel_centre = 440, 300
    funnel = morph[t_centre, 1] / morph[vowel_centre, 1]
    pucker = morph[t_centre, 2] / morph[vowel_centre, 2]
    assert funnel < 0.25 and pucker > 0.4 and funnel < 0.5 * pucker


@pytest.mark.skipif(not espeak_available(),
                    reason="needs espeak-ng (Debian package): run tools/install_speech_deps.sh")
def test_every_bilabial_of_the_three_sentences_closes_the_lips():
    """With espeak's closures given to the stops, each p, b, m of the three sentences has an instant
    where its closure outweighs the vowels around it at least 4 to 1."""
    from facereg.export.speech import SENTENCES
    from facereg.io.speech import synthesize

    for text in SENTENCES:
        speech = synthesize(text)
        fine = np.arange(0.0, speech.duration_s, 0.001)
        opening = viseme_weights(speech.phonemes, fine, group="opening")
        for p in speech.phonemes:
            if p.phoneme in ("p", "b", "m"):
                inside = (fine >= p.start_s) & (fine < p.end_s)
                # p b m (or the rest shape, lips shut too, for a b after a pause) take over the aperture
                assert opening[inside][:, [0, 1]].sum(axis=1).max() > 0.8, (text, p)
