"""A model that did not see its far side: that side filled in by its mirror image before matching."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from facereg.landmarks.match import match_landmarks
from facereg.landmarks.symmetry import complete_by_symmetry, mirror_partners, symmetry_plane
from facereg.mesh import FaceMesh
from facereg.schemes import IBUG68_NAMES

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import ict_face  # noqa: E402


def _cut_left(mesh: FaceMesh, landmarks, keep_mm: float) -> FaceMesh:
    """`mesh` without its triangles more than `keep_mm` to the subject's left of the nose bridge
    (as a scanner 60 deg to the right sees it)."""
    left = landmarks.positions[45] - landmarks.positions[36]
    left /= np.linalg.norm(left)
    x = (mesh.vertices - landmarks.positions[27]) @ left
    keep = (x[mesh.faces] < keep_mm).all(axis=1)
    return FaceMesh(vertices=mesh.vertices, faces=mesh.faces[keep], uv=mesh.uv, face_uv=mesh.face_uv[keep],
                    texture=mesh.texture, name="cut")


def test_mirror_partners_are_an_involution_on_ibug68():
    partner = mirror_partners(IBUG68_NAMES)
    assert (partner[partner] == np.arange(68)).all()
    assert partner[36] == 45 and partner[0] == 16 and partner[30] == 30 and partner[48] == 54
    assert mirror_partners(IBUG68_NAMES[:51]) is None


def test_symmetry_plane_of_mirrored_points():
    rng = np.random.default_rng(0)
    partner = mirror_partners(IBUG68_NAMES)
    half = rng.normal(size=(68, 3)) * 30.0
    points = half.copy()
    points[partner < np.arange(68)] = half[partner[partner < np.arange(68)]] * [-1.0, 1.0, 1.0]
    points[partner == np.arange(68), 0] = 0.0
    normal, centre = symmetry_plane(points + [7.0, 0.0, 0.0], partner)
    assert abs(abs(normal[0]) - 1.0) < 1e-9 and abs(centre[0] - 7.0) < 1e-9


def test_the_cut_side_is_filled_and_the_model_kept_as_it_is():
    face, landmarks = ict_face(2)
    assert complete_by_symmetry(face, landmarks.names, landmarks.positions) is face   # nothing unseen
    cut = _cut_left(face, landmarks, 15.0)
    off = cut.closest_points(landmarks.positions).distance_mm > 2.0
    assert off.sum() >= 15   # the left eye's outer half, brow, jaw
    full = complete_by_symmetry(cut, landmarks.names, landmarks.positions)
    assert complete_by_symmetry(cut, landmarks.names, landmarks.positions) is full   # kept with the model
    assert full.vertex_count > cut.vertex_count
    np.testing.assert_array_equal(full.vertices[:cut.vertex_count], cut.vertices)
    np.testing.assert_array_equal(full.faces[:cut.face_count], cut.faces)
    assert full.has_texture
    distance = full.closest_points(landmarks.positions).distance_mm
    assert np.median(distance[off]) < 1.0 and distance[off].max() < 3.0, distance[off]
    # the added triangles face the way the uncut face does there (the mirror's winding undone)
    added = full.vertices[full.faces[cut.face_count:]].mean(axis=1)
    under = face.closest_points(added)
    agree = np.einsum("kd,kd->k", full.face_normals[cut.face_count:], face.face_normals[under.face_index])
    assert (agree > 0.5).mean() > 0.9 and np.median(under.distance_mm) < 1.0


def test_landmarks_the_model_did_not_see_are_found_on_the_input():
    """Person 2's neutral face cut 15 mm left of the nose bridge (its left eye's outer half, left
    brow and jaw unseen: 22 landmarks off the model's surface) -> the same person's joy, 30 deg
    yaw, whole face. Measured, mean error over those 22: 3.62 mm carried by the deformation field
    alone (before), 1.89 mm on the mirrored side (after); the other 46: 0.82 / 0.70 mm."""
    from synthetic import pose_matrix

    model, model_lm = ict_face(2)
    model = _cut_left(model, model_lm, 15.0)
    scan, truth = ict_face(2, "joy", pose=pose_matrix(-30.0, 0.0, 0.0, (5.0, -3.0, 20.0)))
    off = model.closest_points(model_lm.positions).distance_mm > 2.0
    result = match_landmarks(model, model_lm, scan)
    error = np.linalg.norm(result.landmarks.positions - truth.positions, axis=1)
    assert result.plausibility.plausible
    assert error[off].mean() < 2.6, error[off]
    assert error[~off].mean() < 1.2
