"""Threads in the landmarking (kd-tree queries, the input's tree built during the coarse search):
the same results, bit for bit, with or without them."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facereg import geometry
from facereg.geometry import transform_points
from facereg.mesh import FaceMesh

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import ict_face, pose_matrix  # noqa: E402


def test_query_workers_follow_the_setting_and_the_query_size(monkeypatch):
    monkeypatch.delenv("FACEREG_THREADS", raising=False)
    assert geometry.query_workers(10) == 1
    assert 1 <= geometry.query_workers(100_000) <= 4
    monkeypatch.setenv("FACEREG_THREADS", "1")
    assert geometry.query_workers(100_000) == 1
    monkeypatch.setenv("FACEREG_THREADS", "3")
    assert geometry.query_workers(100_000) == 3
    assert geometry.query_workers(10) == 1
    monkeypatch.setenv("FACEREG_THREADS", "many")   # not a count: the default
    assert 1 <= geometry.query_workers(100_000) <= 4


def _old_jaw_opening(seam, samples, sample_normals, input_mesh, input_samples, *, cap_mm=10.0, iterations=4):
    """The jaw opening as it was written before its queries were batched: one query per opening."""
    from facereg.landmarks.align import _JAW_ANGLES_DEG, _jaw_frame, _rotate_about

    frame = _jaw_frame(seam, samples, sample_normals, input_samples)
    none = (0.0, frame.hinge, seam.axis, np.zeros(3))
    if frame.lower.sum() < 10:
        return none
    hinge, axis, weight, lower, probe, limit = frame
    tree, vertices, normals = input_mesh.kdtree, input_mesh.vertices, input_mesh.vertex_normals
    best, best_score = none, np.inf
    for angle in _JAW_ANGLES_DEG:
        turned = _rotate_about(samples, hinge, axis, angle, weight)
        moving = turned[lower]
        shift = np.zeros(3)
        for _ in range(iterations):
            distance, index = tree.query(moving + shift)
            residual = np.einsum("ij,ij->i", normals[index], vertices[index] - moving - shift)
            keep = distance <= np.quantile(distance, 0.8)
            shift = shift + np.linalg.lstsq(normals[index[keep]], residual[keep], rcond=None)[0]
            length = np.linalg.norm(shift)
            if length > limit:
                shift *= limit / length
        moved = turned + weight[:, None] * shift
        forward = np.minimum(tree.query(moved[lower])[0], cap_mm).mean()
        backward = np.minimum(cKDTree(moved).query(probe)[0], cap_mm).mean() if len(probe) else 0.0
        if forward + backward < best_score - 1e-9:
            best, best_score = (float(angle), hinge, axis, shift), forward + backward
    return best


def test_jaw_opening_is_the_one_query_per_opening_search_bit_for_bit(ict_archive, monkeypatch):
    from facereg.landmarks import align

    model, model_lm = ict_face(0)
    scan, _ = ict_face(0, "surprise", pose=pose_matrix(-15, 8, -4, (20.0, 0.0, 500.0)))
    fit = align.align_model(model, model_lm, scan)
    calls = []
    original = align._jaw_opening

    def spy(*args, **kwargs):
        result = original(*args, **kwargs)
        calls.append((args, kwargs, result))
        return result

    monkeypatch.setattr(align, "_jaw_opening", spy)
    field = align.deform_model(model, model_lm, scan, fit)
    assert field.jaw_opening_deg >= 5.0 and len(calls) == 1   # the search ran and found the open jaw
    args, kwargs, result = calls[0]
    expected = _old_jaw_opening(*args, **kwargs)
    assert result[0] == expected[0]
    for got, want in zip(result[1:], expected[1:]):
        np.testing.assert_array_equal(got, want)


def test_deformation_is_the_same_with_or_without_query_threads(ict_archive, monkeypatch):
    from facereg.landmarks.align import align_model, deform_model

    model, model_lm = ict_face(0)
    scan, _ = ict_face(0, "joy", pose=pose_matrix(10, -5, 3, (0.0, 10.0, 450.0)))
    fit = align_model(model, model_lm, scan)
    monkeypatch.setattr(geometry, "_PARALLEL_QUERIES", 1)   # every query threaded when threads are on
    fields = []
    for threads in ("1", "2"):
        monkeypatch.setenv("FACEREG_THREADS", threads)
        fresh = FaceMesh(vertices=scan.vertices, faces=scan.faces)   # no tree or normals carried over
        fields.append(deform_model(model, model_lm, fresh, fit))
    np.testing.assert_array_equal(fields[0].translations, fields[1].translations)
    assert fields[0].jaw_opening_deg == fields[1].jaw_opening_deg


def _big_grid(n: int = 160) -> FaceMesh:
    u, v = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    vertices = np.column_stack([u.ravel(), v.ravel(), np.sin(u.ravel() / 7.0) * 3.0])
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return FaceMesh(vertices=vertices, faces=np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])]))


def _wait_for_tree_threads() -> None:
    for thread in threading.enumerate():
        if thread.name == "facereg-kdtree":
            thread.join(timeout=30)


@pytest.mark.parametrize("threads", ["1", "2"])
def test_the_input_tree_built_ahead_answers_as_a_fresh_one(monkeypatch, threads):
    from facereg.landmarks.match import _tree_soon

    monkeypatch.setenv("FACEREG_THREADS", threads)
    mesh = _big_grid()
    _tree_soon(mesh)
    _wait_for_tree_threads()
    assert ("kdtree" in mesh.__dict__) == (threads != "1")   # threads off: nothing started
    points = transform_points(mesh.vertices[::37] + 0.3, np.eye(4))
    distance, index = mesh.kdtree.query(points)
    fresh_distance, fresh_index = cKDTree(mesh.vertices).query(points)
    np.testing.assert_array_equal(distance, fresh_distance)
    np.testing.assert_array_equal(index, fresh_index)
