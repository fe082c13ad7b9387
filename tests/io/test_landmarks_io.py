"""Landmark formats: round trips, the menpo3d reordering, unit handling and bad files."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.errors import InputFileError, LandmarkFitError
from facereg.io import load_mesh
from facereg.io.landmarks import Landmarks, check_landmarks_fit, read_landmarks, write_landmarks
from facereg.schemes import FACEREG48_IBUG, IBUG68_NAMES, SCHEMES


def _random_landmarks(scheme="ibug68", seed=0):
    rng = np.random.default_rng(seed)
    count = len(SCHEMES[scheme].names)
    return Landmarks.from_scheme(scheme, rng.uniform(-70, 70, (count, 3)),
                                 vertex_index=np.arange(count), pinned=np.arange(count) % 5 == 0)


@pytest.mark.parametrize("suffix", [".json", ".pp", ".ljson"])
@pytest.mark.parametrize("scheme", ["ibug68", "facereg48"])
def test_round_trip_every_format(tmp_path, suffix, scheme):
    landmarks = _random_landmarks(scheme)
    write_landmarks(tmp_path / f"l{suffix}", landmarks)
    back = read_landmarks(tmp_path / f"l{suffix}", unit="mm")
    assert back.scheme == scheme
    assert back.names == landmarks.names
    assert np.abs(back.positions - landmarks.positions).max() < 1e-5
    if suffix == ".json":   # only our format carries vertex indices and pins
        assert np.array_equal(back.vertex_index, landmarks.vertex_index)
        assert np.array_equal(back.pinned, landmarks.pinned)


@pytest.mark.parametrize("suffix", [".pp", ".ljson", ".json"])
def test_written_unit_is_the_meshs_unit(tmp_path, suffix):
    landmarks = _random_landmarks()
    write_landmarks(tmp_path / f"l{suffix}", landmarks, unit="um")
    back = read_landmarks(tmp_path / f"l{suffix}", unit="um")
    assert np.abs(back.positions - landmarks.positions).max() < 1e-5
    if suffix != ".json":  # the spread of micrometre positions gives the unit away too
        assert np.allclose(read_landmarks(tmp_path / f"l{suffix}").positions, landmarks.positions)


def test_json_extras_survive(tmp_path):
    landmarks = Landmarks.from_scheme("facereg48", np.zeros((48, 3)) + np.arange(48)[:, None],
                                      extras={"confidence": np.linspace(0, 1, 48)})
    write_landmarks(tmp_path / "l.json", landmarks)
    back = read_landmarks(tmp_path / "l.json")
    assert np.allclose(back.extras["confidence"], np.linspace(0, 1, 48))


def test_subset_to_48_scheme():
    landmarks = _random_landmarks()
    subset = landmarks.to_scheme("facereg48")
    assert subset.scheme == "facereg48" and len(subset) == 48
    assert np.array_equal(subset.positions, landmarks.positions[list(FACEREG48_IBUG)])


def test_james_is_reordered_to_ibug(menpo_dir):
    landmarks = read_landmarks(menpo_dir / "james.ljson")
    assert landmarks.scheme == "ibug68" and landmarks.names == IBUG68_NAMES
    p = landmarks.positions
    # 36 and 45 are the outer eye corners: outermost points of their eyes along x.
    assert p[36, 0] == p[36:42, 0].min() and p[45, 0] == p[42:48, 0].max()
    assert 85 < np.linalg.norm(p[36] - p[45]) < 100          # outer canthi (NOTES.md: 95.2 mm)
    eye_centres = np.linalg.norm(p[36:42].mean(0) - p[42:48].mean(0))
    assert 60 < eye_centres < 75                               # NOTES.md: 66.5 mm
    # Brows above the eyes, nose tip in front, chin lowest.
    assert p[17:27, 1].mean() > p[36:48, 1].mean() > p[30, 1] > p[57, 1] > p[8, 1]
    mesh = load_mesh(menpo_dir / "james.obj")
    assert np.median(check_landmarks_fit(landmarks, mesh)) < 1.0


def test_template_landmarks_in_micrometres(menpo_dir):
    landmarks = read_landmarks(menpo_dir / "template.ljson")
    assert np.linalg.norm(landmarks.positions[36] - landmarks.positions[45]) == pytest.approx(87.3, abs=0.5)


def test_landmarks_of_another_mesh_do_not_fit(menpo_dir):
    mesh = load_mesh(menpo_dir / "james.obj")
    template_landmarks = read_landmarks(menpo_dir / "template.ljson")
    with pytest.raises(LandmarkFitError) as info:
        check_landmarks_fit(template_landmarks, mesh)
    assert "from the surface of james.obj: they belong to another mesh, frame or unit" in info.value.message


@pytest.mark.parametrize("name,text,message", [
    ("a.txt", "", "unsupported landmark format '.txt'; use one of .json, .pp, .ljson"),
    ("b.json", "{", "not valid JSON (Expecting property name enclosed in double quotes: line 1 column 2 (char 1))"),
    ("c.json", "{}", 'not a facereg landmark file (no "format": "facereg.landmarks"); use .pp or .ljson for other tools\' files'),
    ("d.pp", "<PickedPoints>", "not a valid MeshLab .pp XML file (no element found: line 1, column 14)"),
    ("e.pp", "<PickedPoints><point x='1' y='2'/></PickedPoints>", "a <point> lacks a numeric x, y or z attribute"),
    ("f.ljson", '{"groups": {}}', "not a menpo LJSON landmark file (no groups/landmarks/points)"),
    ("g.json", '{"format": "facereg.landmarks", "landmarks": [{"name": "a"}]}',
     "each landmark needs a name and a position [x, y, z]"),
])
def test_bad_landmark_files(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(InputFileError) as info:
        read_landmarks(tmp_path / name)
    assert info.value.message == message


def test_missing_landmark_file(tmp_path):
    with pytest.raises(InputFileError) as info:
        read_landmarks(tmp_path / "none.json")
    assert str(info.value) == f"{tmp_path / 'none.json'}: landmark file not found"
