"""ASCII .fap reader/writer: every real sample, each quirk on inline text, malformed-file messages."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from facereg.errors import InputFileError
from facereg.io.fap import (FapStream, fap_stream_from_amplitudes, format_fap, parse_fap_text, read_fap,
                            read_fdp, write_fap)


def _mask(*faps: int, flags: int = 68) -> str:
    return " ".join("1" if n in faps else "0" for n in range(1, flags + 1))


# (file, version, frame rate, frames, first frame number, FAPs ever on) from SOURCES.md and the doc.
SAMPLES = [
    ("greta/1-Welcome_1.fap", "2.1", 25, 1, 0, {1}),
    ("greta/AU_Interpolation_1131.fap", "2.1", 25, 1, 0, {19, 20, 21, 22}),
    ("greta/AU_Interpolation_2.fap", "2.1", 25, 1, 0,
     {*range(3, 14), 16, 17, 41, 42, *range(51, 64)}),
    ("vreng/joy.fap", "2.1", 10, 20, 0, {*range(31, 39), *range(51, 61)}),
    ("vreng/anger.fap", "2.1", 10, 23, 0, {*range(31, 39), *range(51, 61)}),
    ("vreng/fear.fap", "2.1", 10, 14, 0, {*range(31, 39), *range(51, 61)}),
    ("vreng/sad.fap", "2.1", 10, 14, 0, {*range(31, 39), *range(51, 61)}),
    ("vreng/surp.fap", "2.1", 10, 15, 0, {*range(31, 39), *range(51, 61)}),
    ("vreng/eyes.fap", "2.0", 2, 52, 1, set(range(19, 27))),
    ("vreng/jag.fap", "2.0", 5, 169, 0, set(range(3, 69))),
    ("xface/joy.fap", "2.1", 25, 108, 0, None),
    ("xface/anger.fap", "2.1", 25, 108, 0, None),
    ("xface/disgust.fap", "2.1", 25, 107, 0, None),
    ("xface/fear.fap", "2.1", 25, 107, 0, None),
    ("xface/happy-for.fap", "2.1", 25, 107, 0, None),
    ("xface/hate.fap", "2.1", 25, 107, 0, None),
    ("xface/pride.fap", "2.1", 25, 107, 0, None),
    ("xface/beg.fap", "2.1", 25, 107, 0, None),
    ("xface/test.fap", "2.1", 25, 43, 0, None),
]


@pytest.mark.shared_data
@pytest.mark.parametrize("name, version, fps, frames, first, faps_on", SAMPLES, ids=[s[0] for s in SAMPLES])
def test_every_sample_file_parses(fap_dir, name, version, fps, frames, first, faps_on):
    stream = read_fap(fap_dir / name)
    assert (stream.version, stream.frame_rate, stream.frame_count) == (version, fps, frames)
    assert stream.frame_numbers[0] == first
    assert np.array_equal(stream.frame_numbers, first + np.arange(frames))
    if faps_on is not None:
        assert set(np.flatnonzero(stream.mask.any(axis=0)) + 1) == faps_on
    assert np.isfinite(stream.values[stream.mask]).all()
    assert np.isnan(stream.values[~stream.mask]).all()


@pytest.mark.shared_data
def test_sample_files_are_the_documented_ones(fap_dir):
    # SOURCES.md checksums: the assertions below are about exactly these files.
    digest = hashlib.sha256((fap_dir / "vreng/jag.fap").read_bytes()).hexdigest()[:16]
    assert digest == "be646a9d98dd1577"


@pytest.mark.shared_data
def test_sample_values_match_the_doc(fap_dir):
    greta = read_fap(fap_dir / "greta/AU_Interpolation_1131.fap")      # 69 mask flags
    assert greta.name == "AU Interpolation_1131.fap"                     # name with a space
    assert greta.values[0, 18:22].tolist() == [626, 626, 133, 133]
    welcome = read_fap(fap_dir / "greta/1-Welcome_1.fap")               # one-number FAP 1
    assert welcome.mask[0, 0] and welcome.viseme[0].tolist() == [0, 0, 63, 0]
    jag = read_fap(fap_dir / "vreng/jag.fap")                            # tabs + CRLF, 2.0
    assert jag.name == "jag" and np.nanmax(jag.values[:, 48]) == 56298  # head yaw peak (doc 6.1)
    xface = read_fap(fap_dir / "xface/fear.fap")
    assert xface.name == r"C:\Users\balci\Work\FACE\exml2fap\files\TempFile"
    assert np.nanmax(xface.values[:, 2]) == 713                          # large open_jaw (doc 6.1)
    surprise = read_fap(fap_dir / "vreng/surp.fap")
    assert surprise.name == "surprise.fap"
    assert np.nanmin(surprise.values[:, 51]) == -997 and np.nanmin(surprise.values[:, 56:58]) == -979


@pytest.mark.shared_data
@pytest.mark.parametrize("name", [s[0] for s in SAMPLES])
def test_sample_round_trip(fap_dir, tmp_path, name):
    stream = read_fap(fap_dir / name)
    write_fap(tmp_path / "out.fap", stream)
    again = read_fap(tmp_path / "out.fap")
    assert np.array_equal(again.mask, stream.mask)
    assert np.array_equal(again.values, stream.values, equal_nan=True)
    assert np.array_equal(again.viseme, stream.viseme, equal_nan=True)
    assert np.array_equal(again.frame_numbers, stream.frame_numbers)
    assert (again.version, again.frame_rate) == (stream.version, stream.frame_rate)
    assert again.name == "_".join(stream.name.split())
    assert [p.name for p in tmp_path.iterdir()] == ["out.fap"]         # no temporary file left


def test_round_trip_of_a_made_stream(tmp_path):
    rng = np.random.default_rng(7)
    values = np.round(rng.normal(0, 300, size=(5, 68)), 2)
    values[:, 2] = np.abs(values[:, 2])
    values[1, 10] = np.nan
    viseme = np.array([[3, 1, 20, 0]] * 5, dtype=float)
    expression = np.array([[1, 40, 6, 10, 0, 0]] * 5, dtype=float)
    stream = FapStream(values=values, frame_rate=12.5, name="made stream", viseme=viseme,
                       expression=expression, frame_numbers=np.arange(5) + 10)
    write_fap(tmp_path / "made.fap", stream)
    text = (tmp_path / "made.fap").read_text()
    assert text.splitlines()[0] == "2.1 made_stream 12.5 5"
    again = read_fap(tmp_path / "made.fap")
    assert np.array_equal(again.values, stream.values, equal_nan=True)
    assert np.array_equal(again.expression, expression) and np.array_equal(again.viseme, viseme)
    assert again.frame_numbers.tolist() == [10, 11, 12, 13, 14]
    assert not again.mask[1, 10] and again.mask[1, 11]


def test_write_replaces_an_existing_file_atomically(tmp_path):
    target = tmp_path / "a.fap"
    target.write_text("old")
    write_fap(target, fap_stream_from_amplitudes(np.zeros((2, 68)), frame_rate=25))
    assert read_fap(target).frame_count == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.fap"]


def test_stream_from_amplitudes_masks_zeros_like_xface():
    amplitudes = np.zeros((3, 68))
    amplitudes[1, 2] = 200.0
    stream = fap_stream_from_amplitudes(amplitudes, frame_rate=25)
    assert stream.mask.sum() == 1 and stream.mask[1, 2]
    lines = format_fap(stream).splitlines()
    assert lines[2] == "0" and lines[4] == "1 200"                      # frame 0: no values
    assert np.array_equal(stream.low_level(), amplitudes)


def test_low_level_zero_or_hold():
    text = "\n".join(["2.1 x 25 3", _mask(3), "0 100", _mask(), "1", _mask(3), "2 300"])
    stream = parse_fap_text(text)
    assert stream.low_level()[:, 2].tolist() == [100, 0, 300]
    assert stream.low_level(hold=True)[:, 2].tolist() == [100, 100, 300]
    assert stream.times_s.tolist() == [0, 0.04, 0.08]


# --- quirks, each on a small inline file --------------------------------------------------------------------
def test_quirk_version_2_0_and_2_1():
    for version in ("2.0", "2.1"):
        stream = parse_fap_text(f"{version} a 10 1\n{_mask(19)}\n0 1080\n")
        assert stream.version == version and stream.values[0, 18] == 1080


def test_quirk_comments_and_blank_lines():
    text = f"# made by hand\n\n2.1 a 25 1\n# a comment between\n{_mask(3)}\n\n   # indented comment\n0 5\n"
    assert parse_fap_text(text).values[0, 2] == 5


def test_quirk_crlf_cr_tabs_trailing_spaces_and_bom():
    lines = ["2.1\tb\t5\t1", "\t".join(_mask(3, 4).split()) + " \t", "0\t7\t-8  "]
    for end in ("\r\n", "\r", "\n"):
        stream = parse_fap_text("\ufeff" + end.join(lines) + end)
        assert stream.name == "b" and stream.values[0, 2:4].tolist() == [7, -8]


def test_quirk_greta_69_mask_flags():
    stream = parse_fap_text(f"2.1 g 25 1\n{_mask(19, 20, flags=69)} \n0 626 626 \n")
    assert stream.values[0, 18:20].tolist() == [626, 626]
    assert stream.mask.shape == (1, 68)


def test_quirk_names_with_spaces_windows_paths_and_no_name():
    assert parse_fap_text(f"2.1 AU Interpolation_1131.fap 25 1\n{_mask()}\n0\n").name == "AU Interpolation_1131.fap"
    assert parse_fap_text(f"2.1 C:\\Users\\x y\\25 25 1\n{_mask()}\n0\n").name == "C:\\Users\\x y\\25"
    assert parse_fap_text(f"2.1 25 1\n{_mask()}\n0\n").name == ""


def test_quirk_frame_numbers_start_at_1_and_are_not_indices():
    stream = parse_fap_text(f"2.0 e 2 2\n{_mask(19)}\n1 10\n{_mask(19)}\n7 20\n")
    assert stream.frame_numbers.tolist() == [1, 7]
    assert stream.values[:, 18].tolist() == [10, 20]


def test_quirk_float_values():
    assert parse_fap_text(f"2.1 f 25 1\n{_mask(3)}\n0 12.5\n").values[0, 2] == 12.5


def test_quirk_viseme_four_numbers_or_greta_one():
    xface = parse_fap_text(f"2.1 v 25 1\n{_mask(1, 3)}\n0 10 1 40 0 200\n")
    assert xface.viseme[0].tolist() == [10, 1, 40, 0] and xface.values[0, 2] == 200
    greta = parse_fap_text(f"2.1 v 25 1\n{_mask(1, 3)}\n0 10 200\n")
    assert greta.viseme[0].tolist() == [10, 0, 63, 0] and greta.values[0, 2] == 200


def test_quirk_expression_six_numbers_or_one():
    full = parse_fap_text(f"2.1 e 25 1\n{_mask(1, 2)}\n0 1 2 30 1 1 63 6 20 0 0\n")
    assert full.viseme[0].tolist() == [1, 2, 30, 1]
    assert full.expression[0].tolist() == [1, 63, 6, 20, 0, 0]
    one = parse_fap_text(f"2.1 e 25 1\n{_mask(2)}\n0 3\n")
    assert one.expression[0].tolist() == [3, 63, 0, 0, 0, 0]


def test_truncated_file_can_be_read_leniently():
    text = f"2.1 t 25 3\n{_mask(3)}\n0 1\n{_mask(3)}\n1 2\n{_mask(3)}\n"
    stream = parse_fap_text(text, check_frame_count=False)
    assert stream.frame_count == 2


# --- malformed files: the exact messages ------------------------------------------------------------------
MALFORMED = [
    ("", "empty FAP file: expected a header line '<version> <name> <fps> <frame count>'"),
    ("# only a comment\n", "empty FAP file: expected a header line '<version> <name> <fps> <frame count>'"),
    ("2.1 25\n", "line 1: expected a header '<version> <name> <fps> <frame count>', got '2.1 25'"),
    ("abc joy 25 1\n", "line 1: version 'abc' is not a number like 2.1 (is the header line missing?)"),
    ("2.1 joy fast 1\n", "line 1: frame rate 'fast' is not a positive number"),
    ("2.1 joy 0 1\n", "line 1: frame rate '0' is not a positive number"),
    ("2.1 joy 25 -3\n", "line 1: frame count '-3' is not a whole number >= 0"),
    (f"# c\n2.1 a 25 2\n{_mask(3)}\n0 1\n\n# c\n0 0 1 0 0 0 0 0 0 0 0 0\n1 2\n",
     "line 7: expected 68 mask flags, got 12"),
    (f"2.1 a 25 1\n{_mask(3).replace('0', '2', 1)}\n0 1\n", "line 2: mask flag 1 is '2'; expected 0 or 1"),
    (f"2.1 a 25 1\n{_mask(3, 4)}\n0 1\n",
     "line 3: expected 2 values after the frame number for the 2 FAPs on in the mask of line 2, got 1"),
    (f"2.1 a 25 1\n{_mask(1, 3)}\n0 1 2 3\n",
     "line 3: expected 2 or 5 values after the frame number for the 2 FAPs on in the mask of line 2, got 3"),
    (f"2.1 a 25 1\n{_mask(3)}\nx 1\n", "line 3: frame number 'x' is not a whole number"),
    (f"2.1 a 25 1\n{_mask(3, 4)}\n0 1 zz\n", "line 3: value 'zz' of FAP 4 is not a number"),
    (f"2.1 a 25 1\n{_mask(3)}\n0 inf\n", "line 3: value 'inf' of FAP 3 is not finite"),
    (f"2.1 a 25 2\n{_mask(3)}\n0 1\n{_mask(3)}\n", "line 4: mask line has no value line after it (the file ends)"),
    (f"2.1 a 25 3\n{_mask(3)}\n0 1\n", "line 1: header says 3 frames but the file has 1"),
    (f"2.1 a 25 1\n{_mask(1)}\n0 15 0 63 0\n", "line 3: viseme select [15.0, 0.0] must be whole numbers 0..14"),
    (f"2.1 a 25 1\n{_mask(1)}\n0 1 2 64 0\n", "line 3: viseme blend [64.0] must be in 0..63"),
    (f"2.1 a 25 1\n{_mask(2)}\n0 7\n", "line 3: expression select [7.0, 0.0] must be whole numbers 0..6"),
]


@pytest.mark.parametrize("text, message", MALFORMED, ids=[m[1][:40] for m in MALFORMED])
def test_malformed_file_message(text, message):
    with pytest.raises(InputFileError) as info:
        parse_fap_text(text, source="bad.fap")
    assert info.value.message == message
    assert info.value.path == Path("bad.fap")
    assert str(info.value) == f"bad.fap: {message}"


def test_read_fap_sets_the_path(tmp_path):
    path = tmp_path / "bad.fap"
    path.write_text("2.1 a 25 1\n0 0 1\n0 1\n")
    with pytest.raises(InputFileError, match="line 2: expected 68 mask flags, got 3") as info:
        read_fap(path)
    assert info.value.path == path
    with pytest.raises(InputFileError, match="cannot read") as info:
        read_fap(tmp_path / "missing.fap")
    assert info.value.path == tmp_path / "missing.fap"


def test_latin1_header_is_read(tmp_path):
    path = tmp_path / "w.fap"
    path.write_bytes(f"2.1 C:\\Dat\xe9 25 1\n{_mask(3)}\n0 5\n".encode("latin-1"))
    assert read_fap(path).name == "C:\\Daté"


def test_stream_rejects_inconsistent_arrays():
    with pytest.raises(ValueError, match="values must have shape"):
        FapStream(values=np.zeros((2, 67)), frame_rate=25)
    with pytest.raises(ValueError, match="FAP 1 is on"):
        FapStream(values=np.zeros((1, 68)), frame_rate=25, mask=np.ones((1, 68), bool))
    stream = FapStream(values=np.zeros((1, 68)), frame_rate=25)
    with pytest.raises(ValueError):
        stream.values[0, 3] = 1.0                                           # read-only


# --- Xface .fdp ----------------------------------------------------------------------------------------
@pytest.mark.shared_data
def test_read_alice_fdp(fap_dir):
    fdp = read_fdp(fap_dir / "xface/alice.fdp")
    assert fdp.fapu == {"ENS0": 51.0, "ES0": 69.0, "IRISD0": 16.0, "MNS0": 30.0, "MW0": 50.0}
    assert fdp.translation.tolist() == [0, -1, -659]
    assert len(fdp.items) == 35 and len(fdp.entities) == 29
    chin = fdp.items[0]
    assert (chin.name, chin.index, len(chin.indices)) == ("2.1", 2395, 214)
    assert chin.influences[0].fap == 3 and chin.influences[0].type == "RaisedCosInfluenceSph"   # 0-based 2
    aliases = {e.alias for e in fdp.entities if e.category == "Viseme"}
    assert {"aah", "b"} <= aliases


def test_read_fdp_errors(tmp_path):
    path = tmp_path / "x.fdp"
    path.write_text("<xfdp><head>\n<fapu ES0='1'/>\n</xfdp>")
    with pytest.raises(InputFileError, match="line 3: not valid FDP XML"):
        read_fdp(path)
    path.write_text("<other/>")
    with pytest.raises(InputFileError, match="expected <xfdp>"):
        read_fdp(path)
