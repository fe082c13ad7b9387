"""Unreliable vertices: OUTSIDE displacements are filled from reliable neighbours and ignored by the alignment."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from facereg.animation import (HarmonicFill, animate_person, fill_unreliable, reliable_vertices, transfer_expressions,
                               transfer_person, vertex_weights)
from facereg.geometry import transform_points
from facereg.io import save_mesh
from facereg.mesh import FaceMesh
from facereg.registration import BASE, FALLBACK, OUTSIDE, PROJECTED
from facereg.registration.dataset import open_registered, sidecar_path
from helpers import flat_grid


def test_flags_to_weights_and_masks():
    neutral = np.array([PROJECTED, PROJECTED | BASE, FALLBACK, OUTSIDE, PROJECTED], np.uint8)
    expression = np.array([PROJECTED, FALLBACK | BASE, PROJECTED, PROJECTED, OUTSIDE], np.uint8)
    assert np.array_equal(reliable_vertices(neutral, expression), [True, True, True, False, False])
    assert np.allclose(vertex_weights(neutral, expression, fallback_weight=0.5), [1, 0.5, 0.5, 0, 0])
    assert reliable_vertices(None, None) is None and vertex_weights(None) is None


def test_harmonic_fill_reproduces_a_linear_field_and_keeps_known_values():
    vertices, faces = flat_grid(21, 100.0)
    field = vertices @ np.array([[0.1, 0.0, 0.3], [0.02, -0.2, 0.0], [0, 0, 0]]) + [1.0, 2.0, 3.0]
    known = np.linalg.norm(vertices[:, :2] - [10.0, -5.0], axis=1) > 22.0     # an interior hole
    garbage = np.where(known[:, None], field, 1e3)
    filler = HarmonicFill(faces)
    filled = filler.fill(garbage, known)
    assert np.array_equal(filled[known], field[known])
    assert np.abs(filled - field).max() < 1e-8     # the uniform Laplacian of this grid is exact on linear fields
    # (k, n, 3) with one mask per expression; a mask seen before reuses its factorisation.
    stack = fill_unreliable(np.stack([garbage, garbage]), faces, np.stack([known, known]), filler=filler)
    assert np.abs(stack - field).max() < 1e-8 and len(filler._cache) == 1
    # Nothing known: no motion.
    assert np.array_equal(filler.fill(garbage, np.zeros(len(vertices), bool)), np.zeros_like(garbage))


@pytest.fixture(scope="module")
def face_with_a_hole():
    """A sphere face, a smooth expression, and a patch on the expression's flank with no scan (garbage)."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=80.0)
    vertices, faces = np.array(mesh.vertices), np.array(mesh.faces, dtype=np.int64)
    distance = np.linalg.norm(vertices - [0, -80, 0], axis=1)
    bump = np.where(distance < 60, np.cos(0.5 * np.pi * distance / 60) ** 2, 0.0)[:, None] * [0.0, 4.0, 10.0]
    hole = np.linalg.norm(vertices - [25, -70, 25], axis=1) < 18.0             # on the bump's flank
    rng = np.random.default_rng(7)
    expression = vertices + bump
    expression[hole] += rng.normal(0, 15.0, (hole.sum(), 3))                   # where the scan had no surface
    status = np.full(len(vertices), PROJECTED, np.uint8)
    status[hole] = OUTSIDE
    assert 10 < hole.sum() < 0.05 * len(vertices)
    assert np.linalg.norm(bump[hole], axis=1).mean() > 2.0
    return vertices, faces, bump, hole, expression, status


def _error(displacements, truth, hole):
    return float(np.linalg.norm(displacements[hole] - truth[hole], axis=1).max())


@pytest.mark.parametrize("method", ["plain", "deformation"])
def test_transfer_from_obj_files_fills_outside_vertices_from_the_sidecar(face_with_a_hole, helpers, tmp_path, method):
    vertices, faces, bump, hole, expression, status = face_with_a_hole
    pose = helpers.pose(3, angle_rad=0.3)
    save_mesh(tmp_path / "a0.obj", FaceMesh(vertices, faces))
    save_mesh(tmp_path / "a_joy.obj", FaceMesh(transform_points(expression, pose), faces))
    save_mesh(tmp_path / "b0.obj", FaceMesh(vertices, faces))
    unfilled = transfer_expressions(tmp_path / "a0.obj", [tmp_path / "a_joy.obj"], tmp_path / "b0.obj",
                                    method=method, unit="mm")       # no sidecar: garbage copied
    np.savez(sidecar_path(tmp_path / "a_joy.obj"), status=status)
    filled = transfer_expressions(tmp_path / "a0.obj", [tmp_path / "a_joy.obj"], tmp_path / "b0.obj",
                                  method=method, unit="mm")
    before, after = _error(unfilled.displacements[0], bump, hole), _error(filled.displacements[0], bump, hole)
    assert before > 10.0
    assert after < 1.5, (before, after)
    outside_hole = ~hole & (np.linalg.norm(bump, axis=1) > 0)
    assert np.abs(filled.displacements[0][outside_hole] - bump[outside_hole]).max() < 0.5


def test_dataset_animation_and_transfer_use_the_status_flags(face_with_a_hole, helpers, tmp_path):
    vertices, faces, bump, hole, expression, status = face_with_a_hole
    pose = helpers.pose(5, angle_rad=0.3)
    # The garbage also lies where the alignment would look: a patch off the stable region's reach
    # is not enough, so make it big garbage and check the pose is still recovered exactly.
    root = helpers.registered(tmp_path / "reg", faces,
                              {"a": {"neutral": vertices, "joy": transform_points(expression, pose)},
                               "b": {"neutral": vertices * 1.1}},
                              statuses={("a", "joy"): status}, textured=True)
    animation = animate_person(root, "a")
    assert _error(animation.displacements[0], bump, hole) < 1.5
    assert np.abs(animation.displacements[0][~hole] - bump[~hole]).max() < 0.05
    assert animation.texture is not None and animation.uv is not None       # from the .obj beside the .npy
    moved = transfer_person(root, "a", "b", method="scaled")
    assert _error(moved.displacements[0], 1.1 * bump, hole) < 1.7
    mesh = open_registered(root).mesh("b", "neutral")
    assert mesh.texture is not None and np.array_equal(mesh.vertices, vertices * 1.1)
