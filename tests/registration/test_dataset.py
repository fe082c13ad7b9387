"""Registered dataset writer/reader and the ground-truth evaluation, on a tiny plane 'database'."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.errors import DatasetError
from facereg.io import load_mesh, save_mesh
from facereg.io.landmarks import Landmarks, write_landmarks
from facereg.registration import load_base, register, subdivide
from facereg.registration.dataset import open_registered, register_dataset, save_registration, sidecar_path
from facereg.registration.evaluate import evaluate_registration, reference_points

from test_subdivide import layout_landmarks, on_plane, plane_mesh  # noqa: E402  (same folder)

LEVELS = 2


def make_plane_dataset(root, shifts):
    """Subjects whose 'scan' is the plane and whose ground truth is the plane itself (identity)."""
    base = load_base("ibug68")
    mesh = plane_mesh()
    for subject, shift in shifts.items():
        folder = root / subject
        folder.mkdir(parents=True)
        save_mesh(folder / "neutral.obj", mesh)
        landmarks = layout_landmarks(base, on_plane)
        landmarks = landmarks.with_positions(landmarks.positions + np.array([shift, 0.0, 0.0]))
        write_landmarks(folder / "neutral.landmarks.json", landmarks)
        # Ground truth: scan vertex j is reference vertex j (reference = the plane's own triangles).
        corner = np.full(mesh.vertex_count, -1)
        corner[mesh.faces.ravel()] = np.repeat(np.arange(mesh.face_count), 3)
        bary = np.zeros((mesh.vertex_count, 3))
        position = np.flatnonzero(np.isin(np.arange(3 * mesh.face_count),
                                          np.unique(mesh.faces.ravel(), return_index=True)[1]))
        bary[mesh.faces.ravel()[position], position % 3] = 1.0
        np.savez(folder / "neutral.gt.npz", vertex_face=corner, vertex_barycentric=bary)
    return mesh


def test_register_dataset_roundtrip_and_evaluation(tmp_path):
    shift_mm = 1.5
    mesh = make_plane_dataset(tmp_path / "scans", {"s00": 0.0, "s01": shift_mm})
    calls = []
    registered = register_dataset(tmp_path / "scans", tmp_path / "reg", levels=LEVELS, workers=1,
                                  progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (2, 2)
    again = open_registered(tmp_path / "reg")
    topology = subdivide("ibug68", LEVELS)
    assert np.array_equal(again.faces, topology.faces)
    assert again.scans == (("s00", "neutral"), ("s01", "neutral"))
    a, b = again.vertices("s00", "neutral"), again.vertices("s01", "neutral")
    assert a.shape == b.shape == (topology.vertex_count, 3)
    # Same landmarks shifted by 1.5 mm on a plane: every vertex shifts by exactly 1.5 mm.
    assert np.allclose(b - a, [shift_mm, 0.0, 0.0], atol=1e-6)
    obj = load_mesh(tmp_path / "reg" / "s00" / "neutral.obj")
    assert np.allclose(obj.vertices, a, atol=1e-5)      # shared order, nothing merged
    assert np.array_equal(obj.faces, topology.faces)
    assert again.status("s00", "neutral").dtype == np.uint8
    report = evaluate_registration(tmp_path / "scans", tmp_path / "reg",
                                   reference=(mesh.vertices, mesh.faces))
    assert report["across_people"]["pairs"] == 1
    assert abs(report["across_people"]["mean_mm"] - shift_mm) < 1e-6
    assert report["surface_distance_mm"]["max"] < 1e-6
    assert report["fold_overs"]["total"] == 0
    assert registered.manifest["vertex_count"] == topology.vertex_count


def test_reference_points_interpolates_ground_truth():
    mesh = plane_mesh(half_mm=4.0, step_mm=2.0)
    vertex_face = np.zeros(mesh.vertex_count, dtype=np.int64)
    # Every scan vertex maps to reference triangle 0 with its own barycentric -> a known point.
    rng = np.random.default_rng(3)
    bary = rng.dirichlet([1, 1, 1], size=mesh.vertex_count)
    reference = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    points, valid = reference_points(mesh.faces, np.array([5]), np.array([[0.2, 0.3, 0.5]]), vertex_face,
                                     bary, reference, np.array([[0, 1, 2]]))
    expected = np.array([0.2, 0.3, 0.5]) @ (bary[mesh.faces[5]] @ reference)
    assert valid.all() and np.allclose(points[0], expected)


def test_save_registration_writes_sidecar(tmp_path):
    base = load_base("facereg48")
    mesh = plane_mesh()
    registration = register(mesh, layout_landmarks(base, on_plane), levels=1)
    files = save_registration(tmp_path / "face.obj", registration, mesh)
    assert sidecar_path(tmp_path / "face.obj") in files
    with np.load(sidecar_path(tmp_path / "face.obj")) as side:
        assert np.array_equal(side["status"], registration.status)


def test_open_registered_errors(tmp_path):
    with pytest.raises(DatasetError, match="no manifest.json"):
        open_registered(tmp_path)
    with pytest.raises(DatasetError, match="no scans found"):
        register_dataset(tmp_path, tmp_path / "out")


def test_landmarks_carried_off_the_scan_replace_border_matches():
    from types import SimpleNamespace

    from facereg.registration.dataset import _visible_or_carried

    mesh = plane_mesh(half_mm=60.0)
    matched = np.array([[0.0, 0.0, 0.0], [59.0, 0.0, 0.0], [10.0, 5.0, 0.0]])
    carried = np.array([[0.5, 0.0, 0.0], [75.0, 0.0, -20.0], [10.0, 5.0, 1.5]])   # #1 beyond the border
    match = SimpleNamespace(landmarks=Landmarks("custom", ("a", "b", "c"), matched), initial_positions=carried)
    result = _visible_or_carried(match, mesh)
    assert np.array_equal(result.positions[[0, 2]], matched[[0, 2]])   # seen: the match stays
    assert np.array_equal(result.positions[1], carried[1])             # unseen: the carried position
