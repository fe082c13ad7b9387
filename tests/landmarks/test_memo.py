"""The model cache (facereg.landmarks.memo): a model read from its cache entry finds exactly what
the model read from its file finds, and an entry never outlives a change of the model's files."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from facereg.io import load_mesh, save_mesh
from facereg.io.landmarks import read_landmarks_on, write_landmarks
from facereg.landmarks.match import match_landmarks
from facereg.landmarks.memo import load_model, model_cache_dir, save_model

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import ict_face, pose_matrix  # noqa: E402


@pytest.fixture()
def model_files(tmp_path, monkeypatch):
    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    mesh, landmarks = ict_face(5)
    mesh_path, landmarks_path = tmp_path / "model.ply", tmp_path / "model.json"
    save_mesh(mesh_path, mesh)
    write_landmarks(landmarks_path, landmarks, unit="mm")
    return mesh_path, landmarks_path


def _match(mesh, landmarks_path, scan):
    return match_landmarks(mesh, read_landmarks_on(landmarks_path, mesh), scan).landmarks


def test_cached_model_finds_the_same_landmarks_bit_for_bit(model_files):
    mesh_path, landmarks_path = model_files
    scan = ict_face(2, "joy", pose=pose_matrix(15.0, -5.0, 3.0, (4.0, -7.0, 30.0)))[0]
    plain = _match(load_mesh(mesh_path), landmarks_path, scan)
    first = load_model(mesh_path)            # no entry yet: read from the file, values computed
    from_file = _match(first, landmarks_path, scan)
    save_model(first)
    entries = list(model_cache_dir().glob("*.npz"))
    assert len(entries) == 1
    second = load_model(mesh_path)           # from the entry: mesh arrays and memoised values
    from_cache = _match(second, landmarks_path, scan)
    for other in (from_file, from_cache):
        assert np.array_equal(other.positions, plain.positions)
        assert np.array_equal(other.vertex_index, plain.vertex_index)
        assert np.array_equal(other.extras["cost"], plain.extras["cost"])
    assert np.array_equal(second.vertices, first.vertices) and np.array_equal(second.faces, first.faces)
    assert second.source_unit == first.source_unit and second.name == str(mesh_path)


def test_changed_model_file_is_not_served_from_the_old_entry(model_files):
    mesh_path, _ = model_files
    first = load_model(mesh_path)
    first.vertex_normals
    save_model(first)
    moved = load_mesh(mesh_path).with_vertices(load_mesh(mesh_path).vertices + [0.0, 0.0, 5.0])
    save_mesh(mesh_path, moved)
    again, fresh = load_model(mesh_path), load_mesh(mesh_path)
    assert np.array_equal(again.vertices, fresh.vertices)
    assert not np.array_equal(again.vertices, first.vertices)
    assert np.array_equal(again.vertex_normals, fresh.vertex_normals)   # computed, not the old entry's
    assert len(list(model_cache_dir().glob("*.npz"))) == 1   # the new entry is written by save_model only
    save_model(again)
    assert len(list(model_cache_dir().glob("*.npz"))) == 2


def test_closest_points_near_is_the_aabb_answer():
    """The few-query closest points (no AABB over the whole crop) give the same surface points and
    distances as the mesh's AABB tree, for points on, near and off the surface."""
    from facereg.landmarks.match import closest_points_near

    mesh = ict_face(3)[0]
    rng = np.random.default_rng(4)
    queries = mesh.vertices[rng.integers(0, mesh.vertex_count, 12)] + rng.normal(0.0, 1.5, (12, 3))
    queries[:2] += [0.0, 0.0, 8.0]
    near = closest_points_near(mesh, queries)
    exact = mesh.closest_points(queries)
    assert np.allclose(near.points, exact.points, rtol=0.0, atol=1e-9)
    assert np.allclose(near.distance_mm, exact.distance_mm, rtol=0.0, atol=1e-9)
    assert np.allclose(mesh.barycentric_to_points(near.face_index, near.barycentric), near.points, atol=1e-6)


def test_symmetric_completion_of_a_cached_model_is_kept_on_disk_bit_for_bit(tmp_path, monkeypatch):
    """A model that did not see its far side is matched as its mirror completion: with the model
    cache the completion (and its memoised values) comes from an entry beside the model's, and the
    landmarks found are those of the plain model's completion."""
    from facereg.io.landmarks import read_landmarks
    from facereg.landmarks import symmetry
    from facereg.mesh import FaceMesh

    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    face, landmarks = ict_face(2)
    left = landmarks.positions[45] - landmarks.positions[36]
    x = (face.vertices - landmarks.positions[27]) @ (left / np.linalg.norm(left))
    keep = (x[face.faces] < 15.0).all(axis=1)
    cut = FaceMesh(vertices=face.vertices, faces=face.faces[keep], uv=face.uv, face_uv=face.face_uv[keep],
                   texture=face.texture)
    mesh_path, landmarks_path = tmp_path / "cut.obj", tmp_path / "cut.json"
    save_mesh(mesh_path, cut)
    write_landmarks(landmarks_path, landmarks, unit="mm")
    scan = ict_face(2, "joy", pose=pose_matrix(-30.0, 0.0, 0.0, (5.0, -3.0, 20.0)))[0]
    plain_mesh = load_mesh(mesh_path)
    plain_lm = read_landmarks(landmarks_path)   # (off the cut surface: no fit check)
    assert symmetry.complete_by_symmetry(plain_mesh, plain_lm.names, plain_lm.positions) is not plain_mesh
    plain = match_landmarks(plain_mesh, plain_lm, scan).landmarks
    first = load_model(mesh_path)
    from_file = match_landmarks(first, plain_lm, scan).landmarks
    save_model(first)
    assert len(list(model_cache_dir().glob("*.sym-*.npz"))) == 1
    assert len(list(model_cache_dir().glob("*.npz"))) == 2

    def not_again(*args, **kwargs):
        raise AssertionError("the completion was rebuilt")

    monkeypatch.setattr(symmetry, "_complete", not_again)
    from_cache = match_landmarks(load_model(mesh_path), plain_lm, scan).landmarks
    # the same model object again (a batch worker's next scan): its completion is kept in memory,
    # neither rebuilt nor read back from the entry
    from facereg.landmarks import memo

    monkeypatch.setattr(memo, "_read_entry", not_again)
    again = match_landmarks(first, plain_lm, scan).landmarks
    for other in (from_file, from_cache, again):
        assert np.array_equal(other.positions, plain.positions)
        assert np.array_equal(other.vertex_index, plain.vertex_index)
        assert np.array_equal(other.extras["cost"], plain.extras["cost"])
