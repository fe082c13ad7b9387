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
