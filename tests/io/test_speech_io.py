"""Timed phonemes from Praat TextGrids and aligner CSVs, WAV files, and espeak-ng synthesis."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.errors import InputFileError
from facereg.io.speech import (SILENCE, TimedPhoneme, espeak_available, read_phonemes, read_wav, synthesize,
                               write_wav)

needs_espeak = pytest.mark.skipif(not espeak_available(),
                                  reason="needs espeak-ng (Debian package): run tools/install_speech_deps.sh")

LONG_TEXTGRID = '''File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0
xmax = 1.0
tiers? <exists>
size = 2
item []:
    item [1]:
        class = "IntervalTier"
        name = "words"
        xmin = 0
        xmax = 1.0
        intervals: size = 2
        intervals [1]:
            xmin = 0
            xmax = 0.6
            text = "bob"
        intervals [2]:
            xmin = 0.6
            xmax = 1.0
            text = ""
    item [2]:
        class = "IntervalTier"
        name = "phones"
        xmin = 0
        xmax = 1.0
        intervals: size = 5
        intervals [1]:
            xmin = 0
            xmax = 0.1
            text = ""
        intervals [2]:
            xmin = 0.1
            xmax = 0.2
            text = "B"
        intervals [3]:
            xmin = 0.2
            xmax = 0.45
            text = "AA1"
        intervals [4]:
            xmin = 0.45
            xmax = 0.6
            text = "B"
        intervals [5]:
            xmin = 0.6
            xmax = 1.0
            text = "sp"
'''

SHORT_TEXTGRID = '''File type = "ooTextFile"
Object class = "TextGrid"

0
1.0
<exists>
1
"IntervalTier"
"phones"
0
1.0
4
0.1
0.2
"B"
0.2
0.45
"AA1"
0.45
0.6
"B"
0.6
1.0
""
'''

EXPECTED = [TimedPhoneme(SILENCE, 0.0, 0.1), TimedPhoneme("B", 0.1, 0.2), TimedPhoneme("AA1", 0.2, 0.45),
            TimedPhoneme("B", 0.45, 0.6), TimedPhoneme(SILENCE, 0.6, 1.0)]


def _same(got, expected):
    assert [p.phoneme for p in got] == [p.phoneme for p in expected]
    assert np.allclose([(p.start_s, p.end_s) for p in got], [(p.start_s, p.end_s) for p in expected])


def test_long_textgrid_reads_the_phones_tier(tmp_path):
    path = tmp_path / "bob.TextGrid"
    path.write_text(LONG_TEXTGRID)
    _same(read_phonemes(path), EXPECTED)


def test_short_textgrid_in_utf16_reads_the_same_and_fills_the_leading_gap(tmp_path):
    path = tmp_path / "bob.TextGrid"
    path.write_bytes(b"\xff\xfe" + SHORT_TEXTGRID.encode("utf-16-le"))
    _same(read_phonemes(path), EXPECTED)


def test_mfa_csv_keeps_the_phone_rows(tmp_path):
    path = tmp_path / "bob.csv"
    path.write_text("Begin,End,Label,Type,Speaker\n0.1,0.6,bob,words,s1\n0.1,0.2,B,phones,s1\n"
                    "0.2,0.45,AA1,phones,s1\n0.45,0.6,B,phones,s1\n0.6,1.0,sil,phones,s1\n")
    _same(read_phonemes(path), EXPECTED)


def test_tsv_with_durations_and_a_headerless_csv(tmp_path):
    tsv = tmp_path / "bob.tsv"
    tsv.write_text("phone\tstart\tduration\nB\t0.1\t0.1\nAA1\t0.2\t0.25\nB\t0.45\t0.15\n\t0.6\t0.4\n")
    _same(read_phonemes(tsv), EXPECTED)
    bare = tmp_path / "bare.csv"
    bare.write_text("0.1,0.2,B\n0.2,0.45,AA1\n0.45,0.6,B\n0.6,1.0,sp\n")
    _same(read_phonemes(bare), EXPECTED)


def test_overlapping_and_malformed_files_are_one_line_errors(tmp_path):
    path = tmp_path / "overlap.csv"
    path.write_text("start,end,phone\n0.0,0.3,B\n0.2,0.5,AA1\n")
    with pytest.raises(InputFileError) as error:
        read_phonemes(path)
    assert str(error.value) == (f"{path}: phoneme 'AA1' at 0.2 s overlaps the one before it (ending at 0.3 s)")
    truncated = tmp_path / "cut.TextGrid"
    truncated.write_text(SHORT_TEXTGRID[: SHORT_TEXTGRID.index('"AA1"')])
    with pytest.raises(InputFileError, match="truncated or malformed"):
        read_phonemes(truncated)
    no_header = tmp_path / "words.csv"
    no_header.write_text("word,when\nbob,0.1\n")
    with pytest.raises(InputFileError, match="needs start"):
        read_phonemes(no_header)


def test_wav_round_trip_keeps_samples_and_rate(tmp_path):
    t = np.arange(8000) / 16000
    audio = 0.5 * np.sin(2 * np.pi * 440 * t)
    path = write_wav(tmp_path / "tone.wav", audio, 16000)
    back, rate = read_wav(path)
    assert rate == 16000 and len(back) == len(audio)
    assert np.abs(back - audio).max() < 1e-4


@needs_espeak
def test_espeak_phonemes_cover_the_audio_and_pauses_are_quiet():
    speech = synthesize("Hello world. Bob moved to Paris.", voice="en", rate_wpm=160)
    starts = np.array([p.start_s for p in speech.phonemes])
    ends = np.array([p.end_s for p in speech.phonemes])
    assert starts[0] == 0.0 and np.allclose(ends[:-1], starts[1:]) and abs(ends[-1] - speech.duration_s) < 1e-9
    samples = speech.audio.astype(np.float64)

    def rms(p):
        part = samples[int(p.start_s * speech.sample_rate): int(p.end_s * speech.sample_rate)]
        return float(np.sqrt(np.mean(part ** 2)))

    pauses = [rms(p) for p in speech.phonemes[1:-1] if p.phoneme == SILENCE]
    vowels = [rms(p) for p in speech.phonemes if p.phoneme in ("oU", "3:", "u:", "a")]
    assert pauses and vowels
    # the sentence pause lies where espeak's own audio is silent: its timings match its audio
    assert max(pauses) < 0.1 * np.mean(vowels)


@needs_espeak
def test_espeak_rate_and_voice_errors():
    slow = synthesize("The window is open.", rate_wpm=120)
    fast = synthesize("The window is open.", rate_wpm=240)
    assert fast.duration_s < 0.75 * slow.duration_s
    from facereg.errors import FaceRegError

    with pytest.raises(FaceRegError, match="--voice: espeak-ng has no voice 'xx-zz'"):
        synthesize("hello", voice="xx-zz")


@needs_espeak
def test_espeak_gives_the_same_audio_whatever_was_spoken_before():
    first = synthesize("Please open the window, it is far too warm in here.")
    synthesize("Something else entirely, with a pause.")
    again = synthesize("Please open the window, it is far too warm in here.")
    assert np.array_equal(first.audio, again.audio) and first.phonemes == again.phonemes


# ---- espeak's boundaries moved back onto its audio -----------------------------------------------------
def _tone(seconds, rate, amplitude, f0=120.0):
    t = np.arange(int(round(seconds * rate))) / rate
    return amplitude * np.sin(2 * np.pi * f0 * t)


def test_a_closure_of_zero_samples_joins_the_stop_after_it():
    from facereg.io.speech import closures_to_stops

    rate = 20000
    # vowel 0.10 s (sound 0.06 s, then 0.04 s of digital silence: the closure), p 0.05 s, vowel 0.1 s
    audio = np.concatenate([_tone(0.06, rate, 0.3), np.zeros(int(0.04 * rate)), _tone(0.15, rate, 0.3)])
    phonemes = [TimedPhoneme("a", 0.0, 0.10), TimedPhoneme("p", 0.10, 0.15), TimedPhoneme("a", 0.15, 0.25)]
    moved = closures_to_stops(phonemes, np.round(audio * 32767).astype(np.int16), rate)
    assert moved[1].start_s == pytest.approx(0.06, abs=1e-4) and moved[0].end_s == moved[1].start_s
    assert moved[1].end_s == 0.15 and moved[2] == phonemes[2]            # nothing else moves
    # quiet but not silent (a fricative's noise) is no closure; nor is a pause before a pause
    noisy = audio.copy()
    noisy[int(0.06 * rate): int(0.10 * rate)] = 0.01
    assert closures_to_stops(phonemes, noisy, rate) == phonemes
    paused = [TimedPhoneme(SILENCE, 0.0, 0.10), *phonemes[1:]]
    assert closures_to_stops(paused, audio, rate) == paused


def test_a_vowel_after_a_nasal_starts_at_the_release():
    from facereg.io.speech import nasal_releases

    rate = 20000
    # m murmur (quiet) until 0.18 s, then the vowel loud; espeak's event for the vowel at 0.20 s
    audio = np.concatenate([_tone(0.18, rate, 0.03), _tone(0.2, rate, 0.3)])
    phonemes = [TimedPhoneme("m", 0.0, 0.20), TimedPhoneme("a", 0.20, 0.38)]
    moved = nasal_releases(phonemes, audio, rate)
    assert moved[1].start_s == pytest.approx(0.18, abs=0.004) and moved[0].end_s == moved[1].start_s
    # a liquid opens gradually: espeak's time is kept
    liquid = [TimedPhoneme("l", 0.0, 0.20), TimedPhoneme("a", 0.20, 0.38)]
    assert nasal_releases(liquid, audio, rate) == liquid


@needs_espeak
def test_espeak_stops_own_their_silent_closures():
    """In espeak's audio every phoneme that starts on digital silence starts at that silence's
    beginning (the lips shut for the p of "map" during its closure), and the timings still tile."""
    text = "Bob and Mary bought a map of Paris in June."
    speech = synthesize(text)
    events = synthesize(text, acoustic_boundaries=False)
    assert [p.phoneme for p in speech.phonemes] == [p.phoneme for p in events.phonemes]
    starts = np.array([p.start_s for p in speech.phonemes])
    assert np.allclose([p.end_s for p in speech.phonemes][:-1], starts[1:])
    samples = np.round(speech.audio * 32768).astype(np.int64)
    rate = speech.sample_rate
    moved = {p.phoneme: round(1000 * (e.start_s - p.start_s)) for p, e in zip(speech.phonemes, events.phonemes)
             if e.start_s - p.start_s > 0.02}
    assert {"t", "p"} <= set(moved) and all(20 < ms < 60 for ms in moved.values())
    for p, e in zip(speech.phonemes, events.phonemes):
        if e.start_s - p.start_s > 0.02 and p.phoneme in ("p", "t"):
            closure = samples[int(round(p.start_s * rate)) + 1: int(round(e.start_s * rate)) - 70]
            assert np.all(closure == 0)                    # the moved part is the silent closure
            assert samples[int(round(p.start_s * rate)) - 1] != 0     # and it starts where the sound stops
