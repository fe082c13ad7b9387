"""MPEG-4 face, FAPU and FAP deformation on real face surfaces (ICT-FaceKit instance, james scan)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.csgraph

from facereg import geometry
from facereg.mpeg4.deform import (build_basis, deform, effective_faps, falloff, gaussian_falloff,
                                  surface_graph)
from facereg.mpeg4.face import FP_REGIONS, make_face, mpeg4_frame


@pytest.fixture(scope="module")
def ict(ict_archive):
    from facereg.mpeg4.face import ict_face

    return ict_face()


@pytest.fixture(scope="module")
def james(menpo_dir):
    from facereg.mpeg4.face import load_face

    return load_face(menpo_dir / "james.obj", landmarks_path=menpo_dir / "james.ljson")


def _motion(face, fap: int, value: float) -> np.ndarray:
    """(n, 3) displacement in the face's MPEG-4 frame for one FAP."""
    values = np.zeros(68)
    values[fap - 1] = value
    return (deform(face, values)[0] - face.vertices) @ face.rotation.T


def _rigid(angle_deg: float, axis, shift) -> np.ndarray:
    rotation = geometry.normalize_rows(np.asarray([axis], dtype=float))[0]
    k = np.array([[0, -rotation[2], rotation[1]], [rotation[2], 0, -rotation[0]], [-rotation[1], rotation[0], 0]])
    a = np.radians(angle_deg)
    matrix = np.eye(4)
    matrix[:3, :3] = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    matrix[:3, 3] = shift
    return matrix


def test_frame_of_the_upright_template_face_is_the_identity_rotation(ict):
    # The ICT neutral is upright with +x its left; the frame comes from a schematic face (a formula,
    # not a measurement), so it agrees to within a few degrees.
    angle = np.degrees(np.arccos(np.clip((np.trace(ict.rotation) - 1) / 2, -1, 1)))
    assert angle < 3.0


def test_fapu_is_invariant_to_pose_and_matches_the_landmarks(ict):
    fapu = ict.fapu
    lm = ict.landmarks
    assert fapu.es0_mm == pytest.approx(np.linalg.norm(lm[42:48].mean(0) - lm[36:42].mean(0)), rel=0.01)
    assert fapu.mw0_mm == pytest.approx(np.linalg.norm(lm[54] - lm[48]), rel=0.01)
    assert 50 < fapu.es0_mm < 80 and 10 < fapu.mns0_mm < 35 and 4 < fapu.irisd0_mm < 15
    matrix = _rigid(25.0, (0.3, 1.0, 0.2), (40.0, -12.0, 300.0))
    moved = make_face(geometry.transform_points(ict.vertices, matrix), ict.faces,
                      geometry.transform_points(lm, matrix))
    for name in ("es0_mm", "irisd0_mm", "ens0_mm", "mns0_mm", "mw0_mm"):
        assert getattr(moved.fapu, name) == pytest.approx(getattr(fapu, name), rel=1e-6)
    assert np.allclose(mpeg4_frame(geometry.transform_points(lm, matrix)) @ matrix, ict.to_mpeg4, atol=1e-6)


def test_feature_points_lie_on_the_surface(ict):
    for fp, vertex in ict.fp_vertex.items():
        assert np.allclose(ict.feature_points[fp], ict.vertices[vertex])
    mpeg = {fp: ict.to_mpeg4_points(p[None])[0] for fp, p in ict.feature_points.items()}
    assert mpeg["8.3"][0] > 0 > mpeg["8.4"][0]          # 8.3 is the face's left corner (+x)
    assert mpeg["5.3"][0] > 0 and mpeg["5.3"][1] > mpeg["5.1"][1]   # cheekbone above the mouth-level cheek
    assert mpeg["2.10"][1] > mpeg["2.1"][1]              # chin boss above the chin bottom


def test_falloff_is_one_at_the_fp_and_zero_on_the_region_border(ict):
    graph = surface_graph(ict)
    for fp in ("8.1", "8.3", "4.3", "5.3", "2.1"):
        weights = falloff(ict, fp, graph=graph)
        # the region: its base triangles plus a neighbourhood of the FP (RegionSpec.reach x ES0)
        near = np.isfinite(scipy.sparse.csgraph.dijkstra(graph.adjacency, indices=ict.fp_vertex[fp],
                                                         limit=FP_REGIONS[fp].reach * ict.fapu.es0_mm))
        region = (ict.region_vertex_mask(fp) | near) & ~graph.interior
        assert weights[ict.fp_vertex[fp]] == pytest.approx(1.0)
        assert weights.min() >= 0 and weights.max() <= 1 + 1e-12
        assert np.all(weights[~region & ~graph.interior] == 0)
        outside = graph.adjacency[:, ~region].tocsr()
        border = region & (np.diff(outside.indptr) > 0)
        assert border.any() and np.all(weights[border] == 0), fp
    assert gaussian_falloff([0.0, 1.0], 0.4) == pytest.approx([1.0, 0.0])


def test_open_jaw_moves_the_chin_down_by_value_times_mns(ict, james):
    for face in (ict, james):
        moved = _motion(face, 3, 400)
        motion = moved[face.fp_vertex["2.1"]]
        assert -motion[1] == pytest.approx(400 * face.fapu.MNS, rel=0.01)
        assert abs(motion[0]) < 1e-6 and -motion[2] < 0.8 * -motion[1]   # down more than back
        assert np.abs(moved[face.fp_vertex["8.1"]]).max() < 1e-9   # upper lip stays


def test_lip_corner_faps_move_the_left_corner_up_and_outward(ict):
    corner, other = ict.fp_vertex["8.3"], ict.fp_vertex["8.4"]
    up = _motion(ict, 12, 200)                      # inner-lip FAP, applied to the outer corner 8.3
    assert up[corner] == pytest.approx([0.0, 200 * ict.fapu.MNS, 0.0], abs=1e-9)
    assert np.abs(up[other]).max() < 1e-9
    outward = _motion(ict, 53, 200)
    assert outward[corner] == pytest.approx([200 * ict.fapu.MW, 0.0, 0.0], abs=1e-9)
    right = _motion(ict, 54, 200)
    assert right[other][0] == pytest.approx(-200 * ict.fapu.MW)


@pytest.mark.parametrize("which", ["ict", "james"])
def test_upper_lip_fap_never_moves_the_lower_lip(which, request):
    face = request.getfixturevalue(which)
    surface = ~surface_graph(face).interior     # inner-lip surface of a parted mouth follows its lip
    lower = face.region_vertex_mask("8.2") & surface
    mpeg = face.mpeg4_vertices
    seam_y = face.to_mpeg4_points(face.feature_points["8.3"][None])[0, 1]
    lip_width = face.fapu.mw0_mm
    middle = lower & (np.abs(mpeg[:, 0]) < 0.3 * lip_width) & (mpeg[:, 1] < seam_y - 1.0)
    assert middle.sum() > 10
    motion = _motion(face, 51, -300)                # lift the upper lip by 300 MNS
    assert np.linalg.norm(motion[face.fp_vertex["8.1"]]) == pytest.approx(300 * face.fapu.MNS)
    assert np.abs(motion[middle]).max() < 1e-9
    motion = _motion(face, 52, -300)                # and the lower lip FAP does not move the upper lip
    upper_middle = (face.region_vertex_mask("8.1") & surface & (np.abs(mpeg[:, 0]) < 0.3 * lip_width)
                    & (mpeg[:, 1] > seam_y + 1.0))
    assert np.abs(motion[upper_middle]).max() < 1e-9


def test_eyelid_closes_by_irisd_and_leaves_the_other_lid(ict, james):
    for face in (ict, james):
        motion = _motion(face, 19, 1024)
        assert motion[face.fp_vertex["3.1"]] == pytest.approx([0.0, -face.fapu.irisd0_mm, 0.0], abs=1e-9)
        assert np.abs(motion[face.fp_vertex["3.3"]]).max() < 1e-9
        assert np.abs(motion[face.fp_vertex["3.2"]]).max() < 1e-9   # the other eye


def test_brow_cheek_and_nose_faps_move_their_points(ict):
    cases = ((33, "4.3", "ENS", 1, 1), (36, "4.6", "ENS", 1, 1), (37, "4.1", "ES", 0, -1), (41, "5.3", "ENS", 1, 1),
             (39, "5.1", "ES", 0, 1), (61, "9.1", "ENS", 0, 1), (63, "9.3", "ENS", 1, 1))
    for fap, fp, unit, axis, sign in cases:
        motion = _motion(ict, fap, 100)[ict.fp_vertex[fp]]
        assert motion[axis] == pytest.approx(sign * 100 * ict.fapu.unit(unit)), fap


def test_head_rotation_is_rigid_and_combines_with_other_faps(ict):
    values = np.zeros(68)
    values[48] = 30000      # head_yaw 0.3 rad: the nose turns toward the face's left
    moved = deform(ict, values)[0]
    nose = ict.fp_vertex["9.3"]
    assert ((moved[nose] - ict.vertices[nose]) @ ict.rotation.T)[0] > 5
    edges = geometry.unique_edges(ict.faces)
    before = np.linalg.norm(ict.vertices[edges[:, 0]] - ict.vertices[edges[:, 1]], axis=1)
    after = np.linalg.norm(moved[edges[:, 0]] - moved[edges[:, 1]], axis=1)
    assert np.abs(after - before).max() < 0.01 * before.max()   # piecewise-linear rotation ~ rigid
    values[59 - 1] = 200
    both = deform(ict, values)[0]
    assert not np.allclose(both, moved)


def test_deformation_is_equivariant_under_a_rigid_motion_of_the_face(ict):
    matrix = _rigid(-30.0, (1.0, 0.2, 0.0), (5.0, 7.0, -20.0))
    moved = make_face(geometry.transform_points(ict.vertices, matrix), ict.faces,
                      geometry.transform_points(ict.landmarks, matrix))
    values = np.zeros(68)
    values[[2, 18, 30, 51, 58]] = [300, 500, 200, -300, 150]
    expected = geometry.transform_points(deform(ict, values)[0], matrix)
    error = np.linalg.norm(deform(moved, values)[0] - expected, axis=1)
    # exact but for float32 ray casting / closest points (embree), which can pick a neighbouring vertex
    # for a feature point and label a few border triangles or seam edges differently; the falloff's
    # smoothing spreads such a difference over a few mm, at a few hundredths of a weight
    assert np.mean(error < 1e-6) > 0.75 and np.percentile(error, 99) < 0.1 and error.max() < 1.0


def test_inner_lip_faps_drive_the_outer_ones_only_when_those_are_not_sent():
    values = np.zeros((2, 68))
    values[:, 12 - 1] = 100          # raise_l_cornerlip (inner)
    values[1, 59 - 1] = 40           # raise_l_cornerlip_o sent in frame 1
    effective = effective_faps(values)
    assert effective[:, 59 - 1].tolist() == [100, 40]
    assert np.all(effective[:, 12 - 1] == 0)


def test_every_region_is_reachable_on_both_faces(ict, james):
    for face in (ict, james):
        basis = build_basis(face)
        # every target of the default basis moves something
        assert (np.abs(basis.targets).reshape(len(basis.names), -1).max(axis=1) > 0).all()
        for fp in FP_REGIONS:
            assert face.region_vertex_mask(fp).sum() > 20, fp
