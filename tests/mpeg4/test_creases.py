"""FAP deformation without creases: weights continuous in value and gradient across region borders,
and calibrated expressions that read without folding the skin (issue 15, item 3)."""

from __future__ import annotations

import numpy as np
import pytest

from facereg import geometry
from facereg.mpeg4.animate import expression
from facereg.mpeg4.deform import build_basis, gaussian_falloff, gradient_jumps, surface_graph

EXPRESSIONS = ("joy", "sadness", "anger", "fear", "disgust", "surprise")


@pytest.fixture(scope="module")
def james_registered(menpo_dir):
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.mpeg4.face import face_from_mesh
    from facereg.registration.subdivide import register

    scan = load_mesh(menpo_dir / "james.obj")
    # levels 4 as `make demo` (17k vertices): on coarser meshes the last ring before the border is
    # wider and a flat falloff still steps there
    registration = register(scan, read_landmarks(menpo_dir / "james.ljson"), levels=4)
    mesh = registration.to_mesh(scan)
    return face_from_mesh(mesh, mesh.vertices[:68], face_parent=registration.topology.face_parent)


@pytest.fixture(scope="module")
def synthetic_people(ict_archive):
    """Three synthetic people: the ICT-FaceKit identities of `facereg data synth` subjects 0-2."""
    from facereg.datasets.synth import SynthParams, identity_weights
    from facereg.mpeg4.face import ict_face

    return [ict_face(identity_weights(SynthParams(), subject, 100)) for subject in range(3)]


def test_the_falloff_meets_the_border_with_zero_slope():
    t = np.linspace(0.0, 1.0, 2001)
    for sigma in (0.4, 0.5, 0.75):
        w = gaussian_falloff(t, sigma)
        slope = np.gradient(w, t)
        assert w[0] == 1.0 and w[-1] == 0.0 and np.all(np.diff(w) <= 1e-15)
        assert abs(slope[-1]) < 1e-2 and abs(slope[0]) < 1e-2     # a kink at neither end
        assert np.abs(slope).max() < 4.0


def _border_jumps(face) -> np.ndarray:
    """Per linear FAP: the largest jump of its weight's gradient across its region border, x ES0
    (1 = the slope changes by 1 per ES0), away from the lip seam and the eye fissures."""
    graph = surface_graph(face)
    basis = build_basis(face, graph=graph)
    jumps = []
    for k in np.flatnonzero(basis.linear):
        magnitude = np.linalg.norm(basis.targets[k], axis=1)
        jump = gradient_jumps(face, magnitude / magnitude.max(), graph=graph)
        across = jump.border & ~jump.opening
        jumps.append(jump.jump[across].max() * face.fapu.es0_mm if across.any() else 0.0)
    return np.array(jumps)


def test_weights_have_no_gradient_jump_at_region_borders(james_registered, synthetic_people):
    # the shifted Gaussian that stopped at the border with its full slope gave median 3.4, max 29
    # on registered james and median 3.2-3.7, max 21-27 on these people (a visible crease)
    for face in [james_registered, *synthetic_people]:
        jumps = _border_jumps(face)
        assert len(jumps) == 35
        assert np.median(jumps) < 1.5 and jumps.max() < 8.0, (np.median(jumps), jumps.max())


def test_a_gradient_jump_is_measured_where_a_field_kinks(james_registered):
    face = james_registered
    x = face.mpeg4_vertices[:, 0]
    smooth = gradient_jumps(face, 0.01 * x)                # linear: no kink anywhere
    kinked = gradient_jumps(face, 0.01 * np.abs(x))        # a crease along the midline
    # a linear field of 3-D position is not quite linear along a curved face: a little everywhere
    assert np.percentile(smooth.jump, 99) < 0.005
    side = np.sign(face.mpeg4_vertices[:, 0])
    far = np.abs(face.mpeg4_vertices[:, 0]) > 5.0
    tris_span = (side[face.faces].min(axis=1) < 0) & (side[face.faces].max(axis=1) > 0)
    near_midline = np.zeros(face.vertex_count, dtype=bool)
    near_midline[face.faces[tris_span].ravel()] = True
    crossing = near_midline[kinked.edges].all(axis=1) & ~kinked.opening
    away = far[kinked.edges].all(axis=1)
    assert crossing.sum() > 50
    # the slope turns by 0.02 per mm there, shared among the edges of the triangles the kink crosses
    assert np.percentile(kinked.jump[crossing], 90) > 0.01
    assert np.median(kinked.jump[away]) < 0.1 * np.percentile(kinked.jump[crossing], 90)


def _flipped(face, vertices) -> int:
    before = geometry.face_normals(face.vertices, face.faces)
    after = geometry.face_normals(vertices, face.faces)
    valid = geometry.face_areas(face.vertices, face.faces) > 1e-6
    return int(((np.einsum("ij,ij->i", before, after) < 0) & valid).sum())


def test_calibrated_expressions_read_without_folding_the_skin(james_registered):
    face = james_registered
    mpeg = lambda v: face.to_mpeg4_points(v)  # noqa: E731
    neutral = mpeg(face.vertices)
    corners = [face.fp_vertex["8.3"], face.fp_vertex["8.4"]]
    brows = [face.fp_vertex[fp] for fp in ("4.1", "4.2", "4.3", "4.4")]
    moved = {name: mpeg(expression(face, name)) for name in EXPRESSIONS}
    smile = moved["joy"][corners, 1] - neutral[corners, 1]
    assert (smile > 0.12 * face.fapu.mw0_mm).all()                          # corners up >= 6 mm
    assert (moved["sadness"][corners, 1] < neutral[corners, 1] - 3).all()
    assert (moved["surprise"][brows, 1] > neutral[brows, 1] + 0.1 * face.fapu.es0_mm).all()      # >= 6.6 mm
    assert (moved["anger"][brows[:2], 1] < neutral[brows[:2], 1] - 2).all()
    # the cheek lift of joy stays below the smile (Greta's 400 ENS lifted it 19 mm and folded it)
    cheeks = [face.fp_vertex["5.3"], face.fp_vertex["5.4"]]
    assert (moved["joy"][cheeks, 1] - neutral[cheeks, 1] < smile.min()).all()
    flips = {name: _flipped(face, expression(face, name)) for name in EXPRESSIONS}
    assert sum(flips.values()) < 0.002 * len(face.faces) * len(EXPRESSIONS), flips
