"""The 2-D landmark detector on renders of a scan: back-projection, james, fusion, missing model."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from typer.testing import CliRunner

from facereg.cli import app
from facereg.io.landmarks import Landmarks
from facereg.landmarks import detect2d
from facereg.landmarks.align import Alignment
from facereg.landmarks.evaluate import LANDMARK_GROUPS
from facereg.mesh import FaceMesh
from facereg.schemes import IBUG68_NAMES

INSTALL = 'pip install "facereg[detector]" (dlib-bin and face-recognition-models)'


def _need_detector():
    try:
        detect2d.require_detector()
    except detect2d.DetectorMissingError as exc:
        pytest.skip(f"needs the 2-D detector: {exc}")


def _bump(n: int = 81, *, colour: bool = False) -> FaceMesh:
    """A 120 mm square with a 30 mm bump, facing +z (skin-coloured vertices with `colour`)."""
    x, y = np.meshgrid(np.linspace(-60, 60, n), np.linspace(-60, 60, n))
    z = 30.0 * np.exp(-(x ** 2 + y ** 2) / (2 * 25.0 ** 2))
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + n, i.ravel() + n + 1
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    colours = np.tile(np.array([[200, 160, 140]], dtype=np.uint8), (len(vertices), 1)) if colour else None
    return FaceMesh(vertices=vertices, faces=faces, vertex_colors=colours)


class _Result(NamedTuple):   # the MatchResult fields fuse_with_detector reads
    landmarks: Landmarks
    alignment: object = Alignment(np.eye(4), 1.0, 0.0, 1.0, 0)


def test_back_projection_returns_the_surface_point_seen_at_a_pixel():
    mesh = _bump()
    view = detect2d._view(np.zeros(3), np.eye(3), 140.0, 0.5)
    image, face_index, depth = detect2d.render_scan(mesh, view)
    assert image.shape == (*view.shape, 3) and (face_index >= 0).mean() > 0.7
    points = mesh.closest_points(np.array([[0.0, 0.0, 40.0], [20.0, -10.0, 30.0], [-35.0, 25.0, 10.0]])).points
    back, found = detect2d._back_project(mesh, view, view.pixels(points), depth)
    assert found.all()
    # the pixel grid's 0.5 mm rounding is all that separates them
    assert np.linalg.norm(back - points, axis=1).max() < 0.5
    # off the mesh, farther than the contour snap: not found
    off, found = detect2d._back_project(mesh, view, np.array([[-100.0, -100.0]]), depth)
    assert not found.any() and np.isnan(off).all()


def test_detector_finds_james_face_near_its_own_landmarks(menpo_dir):
    _need_detector()
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks

    james = load_mesh(menpo_dir / "james.obj")
    truth = james.closest_points(read_landmarks(menpo_dir / "james.ljson", unit="mm").positions).points
    found = detect2d.detect_landmarks_2d(james, rotation=detect2d.plane_frame(truth), centre=truth[17:].mean(axis=0))
    assert found is not None and found.views >= 3
    assert found.found.sum() >= 64
    errors = np.linalg.norm(found.positions - truth, axis=1)
    group = {g: float(np.nanmean(errors[i])) for g, i in LANDMARK_GROUPS.items()}
    # measured 3.2 mm over the inner 51 (brows 3.5, nose 3.3, eyes 2.2, mouth 3.6) and 13.6 mm on
    # the jaw contour (a silhouette point's depth is ill-defined; see the module docstring)
    assert np.nanmean(errors[17:]) < 4.0, group
    assert group["eyes"] < 3.0 and group["brows"] < 4.5 and group["jaw"] < 16.0, group
    assert np.nanmax(errors[17:]) < 12.0


@pytest.mark.parametrize("colour", [True, False])
def test_ibug_fusion_replaces_brows_halves_the_rest_and_keeps_pinned_and_hidden(monkeypatch, colour):
    mesh = _bump(colour=colour)
    k = len(IBUG68_NAMES)
    rng = np.random.default_rng(0)
    start = mesh.closest_points(np.c_[rng.uniform(-30, 30, (k, 2)), np.full(k, 40.0)]).points
    target = mesh.closest_points(start + np.c_[rng.uniform(-4, 4, (k, 2)), np.zeros(k)]).points
    pinned = np.zeros(k, dtype=bool)
    pinned[30] = True
    visible = np.ones(k, dtype=bool)
    visible[8] = False
    landmarks = Landmarks("ibug68", IBUG68_NAMES, start, pinned=pinned, extras={"visible": visible})
    detected = target.copy()
    detected[48] = np.nan     # not found
    fake = detect2d.Detection2D(detected, np.isfinite(detected).all(axis=1), np.zeros((k, 2)), np.zeros(4), 1.0,
                                None, 0.0, np.zeros(k), 5)
    monkeypatch.setattr(detect2d, "detect_landmarks_2d", lambda *a, **kw: fake)
    monkeypatch.setattr(detect2d, "frame_from_alignment", lambda *a: (np.eye(3), np.zeros(3)))

    fused = detect2d.fuse_with_detector(_Result(landmarks), mesh, model_mesh=mesh, model_landmarks=landmarks,
                                        convention="ibug").landmarks
    moved = fused.extras["detector_found"]
    brows = np.arange(17, 27)
    kept = [8, 30, 48] + ([] if colour else list(brows))   # shaded geometry: the brows are not seen
    assert not moved[kept].any() and moved.sum() == k - len(kept)
    np.testing.assert_array_equal(fused.positions[kept], start[kept])
    if colour:
        np.testing.assert_allclose(fused.positions[brows], target[brows], atol=1e-6)
    rest = np.setdiff1d(np.flatnonzero(moved), brows)
    halfway = mesh.closest_points((start[rest] + target[rest]) / 2).points
    np.testing.assert_allclose(fused.positions[rest], halfway, atol=1e-6)
    assert mesh.closest_points(fused.positions).distance_mm.max() < 1e-6     # on the scan


@pytest.mark.parametrize("colour", [True, False])
def test_calibrated_fusion_moves_only_trusted_points_by_the_model_offset(monkeypatch, colour):
    """The detector is run on the model and on the input (here the same fake detector: the truth
    shifted by a per-point offset); after the model's calibration the detected points land on
    the truth, so fused = structural + 0.3 (brows 0.5) of the way to it. Points the detector put
    more than 3 mm from the model's own landmark, pinned and not visible ones, and the brows of a
    scan without colour keep the structural position."""
    mesh = _bump(colour=colour)
    k = len(IBUG68_NAMES)
    rng = np.random.default_rng(1)
    truth = mesh.closest_points(np.c_[rng.uniform(-30, 30, (k, 2)), np.full(k, 40.0)]).points
    shift = np.c_[rng.uniform(-2.0, 2.0, (k, 2)), np.zeros(k)]
    shift[:17] = [6.0, 0.0, 0.0]            # the jaw: another convention (6 mm off on the model)
    start = mesh.closest_points(truth + np.c_[rng.uniform(-4, 4, (k, 2)), np.zeros(k)]).points
    pinned = np.zeros(k, dtype=bool)
    pinned[30] = True
    visible = np.ones(k, dtype=bool)
    visible[40] = False
    model = Landmarks("ibug68", IBUG68_NAMES, truth)
    landmarks = Landmarks("ibug68", IBUG68_NAMES, start, pinned=pinned, extras={"visible": visible})
    fake = detect2d.Detection2D(truth - shift, np.ones(k, dtype=bool), np.zeros((k, 2)), np.zeros(4), 1.0,
                                None, 0.0, np.zeros(k), 5)
    monkeypatch.setattr(detect2d, "detect_landmarks_2d", lambda *a, **kw: fake)
    monkeypatch.setattr(detect2d, "frame_from_alignment", lambda *a: (np.eye(3), np.zeros(3)))
    monkeypatch.setattr(detect2d, "model_face_frame", lambda *a: np.eye(3))

    calibration = detect2d.calibrate_on_model(mesh, model, use_color=colour)
    np.testing.assert_allclose(calibration.offset_mm, shift, atol=1e-9)   # reproduces the model's landmarks
    fused = detect2d.fuse_with_detector(_Result(landmarks), mesh, model_mesh=mesh, model_landmarks=model).landmarks
    moved = fused.extras["detector_found"]
    brows = np.arange(17, 27)
    kept = list(range(17)) + [30, 40] + ([] if colour else list(brows))
    assert not moved[kept].any() and moved.sum() == k - len(kept)
    np.testing.assert_array_equal(fused.positions[kept], start[kept])
    weight = np.where(np.isin(np.arange(k), brows), 0.5, 0.3)[moved, None]
    expected = mesh.closest_points((1 - weight) * start[moved] + weight * truth[moved]).points
    np.testing.assert_allclose(fused.positions[moved], expected, atol=1e-6)


def test_calibration_is_kept_in_the_model_cache(monkeypatch, tmp_path):
    """The calibration depends only on the model: a second process (a new load_model) reads it
    from the model's cache entry instead of running the detector on the model again; other
    landmarks are another entry."""
    from facereg.io import save_mesh
    from facereg.landmarks import memo

    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "model.ply"
    save_mesh(path, _bump())
    k = len(IBUG68_NAMES)
    truth = np.c_[np.linspace(-20, 20, k), np.zeros(k), np.full(k, 30.0)]
    model = Landmarks("ibug68", IBUG68_NAMES, truth)
    runs = []

    def fake(*a, **kw):
        runs.append(1)
        return detect2d.Detection2D(truth - 1.0, np.ones(k, dtype=bool), np.zeros((k, 2)), np.zeros(4), 1.0,
                                    None, 0.0, np.zeros(k), 3)
    monkeypatch.setattr(detect2d, "detect_landmarks_2d", fake)
    monkeypatch.setattr(detect2d, "model_face_frame", lambda *a: np.eye(3))
    mesh = memo.load_model(path, unit="mm")
    first = detect2d.calibrate_on_model(mesh, model, use_color=False)
    memo.save_model(mesh)
    again = detect2d.calibrate_on_model(memo.load_model(path, unit="mm"), model, use_color=False)
    assert len(runs) == 1
    np.testing.assert_array_equal(again.offset_mm, first.offset_mm)
    np.testing.assert_allclose(first.offset_mm, 1.0)
    other = Landmarks("ibug68", IBUG68_NAMES, truth + 0.5)
    detect2d.calibrate_on_model(memo.load_model(path, unit="mm"), other, use_color=False)
    assert len(runs) == 2


def test_calibration_on_james_reproduces_its_own_landmarks(menpo_dir):
    """The detector calibrated on james (its texture) and run on james again, from the view an
    input gets with the identity alignment: the calibrated points are james's own landmarks, so
    a fusion that starts there leaves them there (and keeps the points it does not trust)."""
    _need_detector()
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks

    james = load_mesh(menpo_dir / "james.obj")
    given = read_landmarks(menpo_dir / "james.ljson", unit="mm")
    truth = Landmarks("ibug68", IBUG68_NAMES, james.closest_points(given.positions).points)
    calibration = detect2d.calibrate_on_model(james, truth, use_color=True)
    trusted = calibration.distance_mm <= 3.0
    assert 20 <= trusted.sum() < 68 and np.isfinite(calibration.offset_mm[trusted]).all()
    rotation, centre = detect2d.frame_from_alignment(james, truth, _Result(truth).alignment)
    detection = detect2d.detect_landmarks_2d(james, rotation=rotation, centre=centre)
    np.testing.assert_allclose(detection.positions[trusted] + calibration.offset_mm[trusted],
                               truth.positions[trusted], atol=1e-6)
    fused = detect2d.fuse_with_detector(_Result(truth), james, model_mesh=james, model_landmarks=truth,
                                        detection=detection).landmarks
    np.testing.assert_array_equal(fused.extras["detector_found"], trusted)
    assert np.linalg.norm(fused.positions - truth.positions, axis=1).max() < 0.05


def test_missing_model_file_says_how_to_install(monkeypatch):
    import importlib.util

    monkeypatch.setattr(detect2d, "_CACHE", None)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    with pytest.raises(detect2d.DetectorMissingError) as caught:
        detect2d.model_path()
    assert str(caught.value) == f"the dlib 68-point model file is not installed: {INSTALL}"


def _landmark_with_detector(tmp_path, detector: str):
    """`facereg landmark` on a one-triangle scan with a missing model landmark file and `--detector`:
    the detector option is checked before any file is read."""
    scan = tmp_path / "scan.obj"
    scan.write_text("v 0 0 0\nv 100 0 0\nv 0 100 0\nf 1 2 3\n")
    return CliRunner().invoke(app, ["landmark", str(scan), "--model", str(scan), "--model-landmarks",
                                    str(tmp_path / "m.json"), "-o", str(tmp_path / "out.json"),
                                    "--detector", detector])


def test_missing_dlib_exits_2_with_one_line(monkeypatch, tmp_path):
    import sys

    monkeypatch.setattr(detect2d, "_CACHE", None)
    monkeypatch.setitem(sys.modules, "dlib", None)     # import dlib raises ImportError
    result = _landmark_with_detector(tmp_path, "dlib")
    assert result.exit_code == 2, result.output
    assert result.stderr == f"error: the dlib face-landmark detector is not installed: {INSTALL}\n"
    assert not (tmp_path / "out.json").exists()


def test_fusion_leaves_the_result_alone_when_the_detector_found_another_face(monkeypatch):
    mesh = _bump()
    k = len(IBUG68_NAMES)
    start = mesh.closest_points(np.c_[np.linspace(-20, 20, k), np.linspace(-20, 20, k), np.full(k, 40.0)]).points
    landmarks = Landmarks("ibug68", IBUG68_NAMES, start)
    elsewhere = mesh.closest_points(start + [30.0, 0.0, 0.0]).points
    fake = detect2d.Detection2D(elsewhere, np.ones(k, dtype=bool), np.zeros((k, 2)), np.zeros(4), 1.0, None, 0.0,
                                np.zeros(k), 5)
    monkeypatch.setattr(detect2d, "detect_landmarks_2d", lambda *a, **kw: fake)
    monkeypatch.setattr(detect2d, "frame_from_alignment", lambda *a: (np.eye(3), np.zeros(3)))

    fused = detect2d.fuse_with_detector(_Result(landmarks), mesh, model_mesh=mesh, model_landmarks=landmarks).landmarks
    assert not fused.extras["detector_found"].any()
    np.testing.assert_array_equal(fused.positions, start)
    assert np.median(fused.extras["detector_distance_mm"]) > 15.0


def test_unknown_detector_is_one_line_exit_2(tmp_path):
    result = _landmark_with_detector(tmp_path, "bogus")
    assert result.exit_code == 2, result.output
    assert result.stderr == "error: unknown --detector 'bogus'; use one of auto, none, dlib, dlib-ibug\n"


@pytest.mark.parametrize("installed", [True, False])
def test_landmark_says_which_detector_ran(menpo_dir, tmp_path, monkeypatch, installed):
    """`--detector auto` (the default) runs dlib when it is installed and says so in one line,
    with how many landmarks it fused (written as the landmark file's `detector_found`); without
    it, the line says none ran and why."""
    import json

    if installed:
        _need_detector()
    else:
        monkeypatch.setattr(detect2d, "detector_installed", lambda: False)
    out = tmp_path / "james.json"
    result = CliRunner().invoke(app, ["landmark", str(menpo_dir / "james.obj"), "--model", str(menpo_dir / "template.ply"),
                                      "--model-landmarks", str(menpo_dir / "template.ljson"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    last = result.stderr.strip().splitlines()[-1]
    entries = json.loads(out.read_text())["landmarks"]
    if installed:
        fused = sum(bool(e["detector_found"]) for e in entries)
        assert last == f"2-D detector: dlib (calibrated on the model), {fused} landmarks fused"
        assert fused > 30    # the template has no colour: james is fused wherever the detector found it
    else:
        assert last == "2-D detector: none (auto: facereg[detector] is not installed)"
        assert all("detector_found" not in e for e in entries)


def test_an_unreadable_model_file_is_one_line_naming_it(monkeypatch, tmp_path):
    # A model file dlib cannot read: one line naming the file and the reinstall command, before
    # any work, never a result without the detector.
    _need_detector()
    broken = tmp_path / "shape_predictor_68_face_landmarks.dat"
    broken.write_bytes(b"not a model")
    monkeypatch.setattr(detect2d, "_CACHE", None)
    monkeypatch.setattr(detect2d, "model_path", lambda: broken)
    with pytest.raises(detect2d.DetectorMissingError) as raised:
        detect2d.require_detector()
    message = str(raised.value)
    assert message.startswith(f"{broken}: dlib cannot read its 68-point model (") and "\n" not in message
    assert message.endswith(f"reinstall it: {INSTALL}")
    assert detect2d._CACHE is None


def _james_detection(menpo_dir):
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks

    james = load_mesh(menpo_dir / "james.obj")
    truth = james.closest_points(read_landmarks(menpo_dir / "james.ljson", unit="mm").positions).points
    return detect2d.detect_landmarks_2d(james, rotation=detect2d.plane_frame(truth), centre=truth[17:].mean(axis=0))


def test_the_prefetched_detector_process_answers_as_this_process_does(menpo_dir, monkeypatch):
    # `facereg landmark` loads dlib's model in a child process while the matching runs; its
    # detections are the same numbers as this process's, and a child that is gone is replaced by
    # this process's own detector, not an error.
    _need_detector()
    monkeypatch.setattr(detect2d, "_CACHE", None)
    monkeypatch.setattr(detect2d, "_PROCESS", None)
    detect2d.require_detector(prefetch=True)
    child = detect2d._PROCESS
    assert child is not None and detect2d._CACHE is None
    remote = _james_detection(menpo_dir)
    assert detect2d._PROCESS is child and child.ready and detect2d._CACHE is None   # all answered by the child
    child.process.kill()
    child.process.wait()
    local = _james_detection(menpo_dir)
    assert detect2d._PROCESS is None and detect2d._CACHE is not None
    assert remote.found.sum() >= 64
    assert np.array_equal(remote.found, local.found)
    assert np.array_equal(remote.positions, local.positions, equal_nan=True)


def test_a_model_file_the_prefetched_process_cannot_read_is_one_line_at_the_first_detection(monkeypatch, tmp_path):
    _need_detector()
    broken = tmp_path / "shape_predictor_68_face_landmarks.dat"
    broken.write_bytes(b"not a model")
    monkeypatch.setattr(detect2d, "_CACHE", None)
    monkeypatch.setattr(detect2d, "_PROCESS", None)
    monkeypatch.setattr(detect2d, "model_path", lambda: broken)
    detect2d.require_detector(prefetch=True)     # returns at once: the child loads
    with pytest.raises(detect2d.DetectorMissingError) as raised:
        detect2d._detect(np.zeros((40, 40, 3), dtype=np.uint8))
    message = str(raised.value)
    assert message.startswith(f"{broken}: dlib cannot read its 68-point model (") and "\n" not in message
    assert detect2d._PROCESS is None
