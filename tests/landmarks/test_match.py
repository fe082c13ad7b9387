"""Structural landmark matching: graphs, pre-alignment, matching, pinned points, invariances."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from facereg.geometry import transform_points
from facereg.io.landmarks import Landmarks
from facereg.landmarks.graph import default_edges, graph_edges, neighbor_lists
from facereg.schemes import get_scheme

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import ict_face, pose_matrix  # noqa: E402


@pytest.fixture(scope="module")
def ict_ready(ict_archive):
    return ict_archive


def _errors(positions, truth):
    return np.linalg.norm(np.asarray(positions) - np.asarray(truth), axis=1)


def _mismatch(errors, truth):
    iod = np.linalg.norm(truth[36] - truth[45])
    return float((errors > 0.1 * iod).mean())


# ----- graphs ----------------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["ibug68", "facereg48"])
def test_default_graph_is_connected_with_several_edges_per_landmark(scheme):
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    k = len(get_scheme(scheme).names)
    edges = default_edges(scheme)
    degree = np.array([len(n) for n in neighbor_lists(edges, k)])
    assert degree.min() >= 3
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), edges.T), shape=(k, k))
    assert connected_components(graph, directed=False)[0] == 1


def test_graph_edges_accepts_names_subsets_and_rejects_custom_names_without_edges():
    names = get_scheme("ibug68").names
    assert np.array_equal(graph_edges(names, edges=[("jaw_00", "jaw_01")]), [[0, 1]])
    subset = names[36:48]
    edges = graph_edges(subset)
    assert len(edges) > 12 and edges.max() < 12
    with pytest.raises(ValueError, match="explicit edges"):
        graph_edges(("a", "b", "c"))


# ----- pre-alignment ---------------------------------------------------------------------------
@pytest.mark.parametrize("pose", [(20, -10, 6, (150.0, -40.0, 600.0)), (-20, 10, -6, (-5.0, 3.0, -300.0))])
def test_align_recovers_a_known_pose(ict_ready, pose):
    from facereg.landmarks.align import align_model

    model, model_lm = ict_face(0)
    matrix = pose_matrix(*pose)
    target = model.transformed(matrix)
    fit = align_model(model, model_lm, target)
    error = _errors(transform_points(model_lm.positions, fit.matrix), transform_points(model_lm.positions, matrix))
    assert error.max() < 1.0
    assert abs(fit.scale - 1.0) < 0.01


def test_align_handles_an_upside_down_axis_convention(ict_ready):
    from facereg.landmarks.align import align_model

    model, model_lm = ict_face(0)
    matrix = pose_matrix(0, 0, 180, (0.0, 0.0, 500.0))     # e.g. a y-down camera frame
    fit = align_model(model, model_lm, model.transformed(matrix))
    error = _errors(transform_points(model_lm.positions, fit.matrix), transform_points(model_lm.positions, matrix))
    assert error.max() < 1.0


# ----- non-rigid pre-alignment ---------------------------------------------------------------------
def test_deformation_of_a_mesh_onto_itself_is_near_zero(ict_ready):
    from facereg.landmarks.align import align_model, deform_model

    model, model_lm = ict_face(0)
    target = model.transformed(pose_matrix(12, -6, 3, (30.0, 10.0, 450.0)))
    fit = align_model(model, model_lm, target)
    field = deform_model(model, model_lm, target, fit)
    aligned = transform_points(model_lm.positions, fit.matrix)
    assert _errors(field.displace(aligned), aligned).max() < 0.5
    assert np.median(np.linalg.norm(field.translations, axis=1)) < 0.1
    assert field.inlier_fraction > 0.9


def test_deformation_follows_an_expression_and_carries_landmarks(ict_ready):
    from facereg.landmarks.align import align_model, deform_model

    model, model_lm = ict_face(0)
    scan, truth = ict_face(0, "surprise", pose=pose_matrix(-15, 8, -4, (20.0, 0.0, 500.0)))
    fit = align_model(model, model_lm, scan)
    aligned = transform_points(model_lm.positions, fit.matrix)
    field = deform_model(model, model_lm, scan, fit)
    rigid_error = _errors(aligned, truth.positions)
    error = _errors(field.displace(aligned), truth.positions)
    assert error.mean() < 0.6 * rigid_error.mean()
    assert error.mean() < 3.0 and field.rms_mm < 1.5


def test_deformation_opens_a_closed_model_mouth_onto_a_hanging_jaw(ict_ready):
    # Surprise drops the jaw ~20 mm: without the lip seam cut and the jaw start the closed model
    # mouth locks onto the input's upper lip and the lower lip and chin stay behind.
    from facereg.landmarks.align import align_model, deform_model, landmark_sides

    model, model_lm = ict_face(0)
    scan, truth = ict_face(0, "surprise", pose=pose_matrix(-15, 8, -4, (20.0, 0.0, 500.0)))
    fit = align_model(model, model_lm, scan)
    aligned = transform_points(model_lm.positions, fit.matrix)
    lower = [8, 55, 56, 57, 58, 59, 65, 66, 67]
    errors = {}
    for cut in (False, True):
        field = deform_model(model, model_lm, scan, fit, cut_lips=cut, open_jaw=cut)
        moved = field.displace(aligned, sides=landmark_sides(model_lm.names, aligned, field.seam))
        errors[cut] = _errors(moved, truth.positions)[lower].mean()
    assert field.jaw_opening_deg >= 5.0
    assert errors[True] < 1.5 < 3.0 < errors[False]
    self_fit = deform_model(model, model_lm, model, align_model(model, model_lm, model))
    assert self_fit.jaw_opening_deg == 0.0


def test_lip_seam_sides_and_schemes_without_lips():
    from facereg.landmarks.align import landmark_sides, lip_seam
    from facereg.schemes import IBUG68_NAMES, schematic_ibug68_3d_mm

    names = list(IBUG68_NAMES)
    positions = schematic_ibug68_3d_mm()
    seam = lip_seam(names, positions)
    sides = landmark_sides(names, positions, seam)
    assert (sides[[51, 62]] == 1).all() and (sides[[57, 66, 8]] == -1).all()
    assert (sides[[30, 27, 36, 45, 48, 54]] >= 0).all() and (sides[[30, 27]] == 1).all()
    assert sides[0] == 0 and sides[16] == 0     # beyond the mouth corners the field is whole
    assert lip_seam(names[:48], positions[:48]) is None


def test_deformation_anchors_pull_points_to_their_targets(ict_ready):
    from facereg.landmarks.align import align_model, deform_model

    model, model_lm = ict_face(0)
    fit = align_model(model, model_lm, model)
    source = model_lm.positions[[48, 54]]
    target = source + [0.0, 4.0, 0.0]
    field = deform_model(model, model_lm, model, fit, anchors=(source, target), anchor_weight=200.0)
    assert _errors(field.displace(source), target).max() < 1.5


def test_deformation_keeps_its_stages_from_the_jaw_start_to_the_final_field(ict_ready):
    from facereg.landmarks.align import align_model, deform_model

    model, model_lm = ict_face(0)
    scan, _ = ict_face(0, "surprise", pose=pose_matrix(-15, 8, -4, (20.0, 0.0, 500.0)))
    fit = align_model(model, model_lm, scan)
    aligned = transform_points(model_lm.positions, fit.matrix)
    field = deform_model(model, model_lm, scan, fit, stiffness=(30.0, 3.0, 0.3))
    assert len(field.stage_translations) == 4
    np.testing.assert_array_equal(field.displace(aligned, stage=3), field.displace(aligned))
    # stage 0 is the jaw opening alone: the upper face has not moved, the chin has
    start = _errors(field.displace(aligned, stage=0), aligned)
    assert start[[27, 30, 36, 45]].max() < 1e-9 and start[8] > 3.0
    assert not np.array_equal(field.displace(aligned, stage=1), field.displace(aligned))


def test_only_the_jaw_contour_follows_the_stiff_stage(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, _ = ict_face(1, pose=pose_matrix(15, -5, 3, (20.0, 0.0, 500.0)))
    stiff = match_landmarks(model, model_lm, scan, contour_stage=1).initial_positions
    final = match_landmarks(model, model_lm, scan, contour_stage=None).initial_positions
    np.testing.assert_array_equal(stiff[17:], final[17:])
    assert (_errors(stiff[:17], final[:17]) > 0.0).all()


# ----- matching --------------------------------------------------------------------------------
def test_self_match_finds_the_model_landmarks(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    matrix = pose_matrix(15, -8, 5, (40.0, -20.0, 500.0))
    result = match_landmarks(model, model_lm, model.transformed(matrix))
    errors = _errors(result.landmarks.positions, transform_points(model_lm.positions, matrix))
    assert np.median(errors) < 1.0 and errors.mean() < 2.0
    assert result.landmarks.names == model_lm.names
    for key in ("cost", "d_a", "d_s", "confidence"):
        assert result.landmarks.extras[key].shape == (68,)
        assert np.isfinite(result.landmarks.extras[key]).all()


@pytest.mark.slow
def test_same_person_expression_errors_under_thresholds(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, truth = ict_face(0, "joy", pose=pose_matrix(20, -10, 6, (100.0, -40.0, 600.0)))
    result = match_landmarks(model, model_lm, scan)
    errors = _errors(result.landmarks.positions, truth.positions)
    rigid = match_landmarks(model, model_lm, scan, deform=False, prior_weight=0.0).landmarks.positions
    assert errors.mean() < 2.5
    assert _mismatch(errors, truth.positions) < 0.03
    assert errors.mean() < _errors(rigid, truth.positions).mean()   # the deformation pays


def test_textured_pair_can_keep_the_deformed_model_point_between_vertices(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, truth = ict_face(0, "joy", pose=pose_matrix(20, -10, 6, (100.0, -40.0, 600.0)))
    result = match_landmarks(model, model_lm, scan)
    found, p0 = result.landmarks.positions, result.initial_positions
    kept = np.linalg.norm(found - p0, axis=1) < 1e-9
    # most landmarks stay at P0, between the scan's vertices (the vertex search alone moved them all)
    assert kept.sum() >= 34 and (scan.kdtree.query(found[kept])[0] > 1e-6).all()
    vertices_only = match_landmarks(model, model_lm, scan, keep_prior_point=False).landmarks.positions
    assert _errors(found, truth.positions).mean() < _errors(vertices_only, truth.positions).mean()
    # geometry-only: vertices, as before
    plain = match_landmarks(model, model_lm, scan, use_color=False).landmarks.positions
    assert np.median(scan.kdtree.query(plain)[0]) < 1e-9


def test_model_landmarks_off_the_model_surface_are_carried_by_the_field(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, truth = ict_face(0, "joy", pose=pose_matrix(10, 0, 0, (0.0, 0.0, 300.0)))
    # Lift three jaw landmarks 6 mm off the model (as for points a scanner did not see).
    lifted = model_lm.positions.copy()
    lifted[[0, 1, 2]] += 6.0 * model.vertex_normals[model_lm.vertex_index[[0, 1, 2]]]
    moved = Landmarks(model_lm.scheme, model_lm.names, lifted, model_lm.vertex_index)
    result = match_landmarks(model, moved, scan)
    errors = _errors(result.landmarks.positions, truth.positions)
    assert np.isfinite(errors).all() and errors.mean() < 3.5


def test_invariant_to_rigid_motion_of_the_input(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, _ = ict_face(0, "joy")
    matrix = pose_matrix(-18, 7, -4, (-250.0, 80.0, 900.0))
    first = match_landmarks(model, model_lm, scan).landmarks.positions
    moved = match_landmarks(model, model_lm, scan.transformed(matrix)).landmarks.positions
    difference = _errors(transform_points(first, matrix), moved)
    # The input is matched in the model's orientation, so most landmarks agree to 1e-10 mm; the
    # alignment's own ~0.01 mm spread can still tip a greedy choice on the lips by a few mm.
    assert np.median(difference) < 0.5
    assert difference.mean() < 2.0


def test_invariant_to_the_unit_of_the_input_file(ict_ready, tmp_path):
    from facereg.io import load_mesh, save_mesh
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, _ = ict_face(0, "joy", pose=pose_matrix(10, 0, 0))
    save_mesh(tmp_path / "scan_mm.obj", scan)
    save_mesh(tmp_path / "scan_m.obj", scan.with_vertices(scan.vertices / 1000.0))
    in_mm = load_mesh(tmp_path / "scan_mm.obj", unit="mm")
    in_m = load_mesh(tmp_path / "scan_m.obj", unit="m")
    assert np.allclose(in_mm.vertices, in_m.vertices, atol=1e-3)
    a = match_landmarks(model, model_lm, in_mm).landmarks.positions
    b = match_landmarks(model, model_lm, in_m).landmarks.positions
    difference = _errors(a, b)
    assert np.median(difference) < 0.01
    assert np.quantile(difference, 0.9) < 0.5


def test_pinned_landmarks_stay_put_exactly(ict_ready):
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    scan, truth = ict_face(0, "surprise", pose=pose_matrix(-10, 5, 3, (0.0, 0.0, 400.0)))
    chosen = [8, 30, 36, 45, 48, 54, 57, 62, 66]
    offset = np.array([0.3, -0.2, 0.1])      # not on a vertex: must still come back unchanged
    pinned = Landmarks("custom", tuple(truth.names[i] for i in chosen), truth.positions[chosen] + offset,
                       pinned=np.ones(len(chosen), dtype=bool))
    result = match_landmarks(model, model_lm, scan, pinned=pinned)
    out = result.landmarks
    assert np.array_equal(out.positions[chosen], truth.positions[chosen] + offset)
    assert out.pinned[chosen].all() and out.pinned.sum() == len(chosen)
    free = np.setdiff1d(np.arange(68), chosen)
    unpinned = match_landmarks(model, model_lm, scan).landmarks.positions
    assert (_errors(out.positions[free], truth.positions[free]).mean()
            <= _errors(unpinned[free], truth.positions[free]).mean() + 0.2)
    assert np.array_equal(result.order[:len(chosen)], chosen)


def test_unknown_pinned_names_are_a_user_error(ict_ready):
    from facereg.errors import LandmarkFitError
    from facereg.landmarks.match import match_landmarks

    model, model_lm = ict_face(0)
    pinned = Landmarks("custom", ("nose_tip",), [[0.0, 0.0, 0.0]], pinned=[True])
    with pytest.raises(LandmarkFitError, match="not among the model"):
        match_landmarks(model, model_lm, model, pinned=pinned)


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_case_template_to_james(menpo_dir):
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.landmarks.match import match_landmarks

    model = load_mesh(menpo_dir / "template.ply")
    model_lm = read_landmarks(menpo_dir / "template.ljson", unit="um")
    scan = load_mesh(menpo_dir / "james.obj")
    truth = scan.closest_points(read_landmarks(menpo_dir / "james.ljson", unit="mm").positions).points
    result = match_landmarks(model, model_lm, scan)
    errors = _errors(result.landmarks.positions, truth)
    # Different people, no colour on the template (false colours): curvature and structure only.
    assert errors.mean() < 11.0
    assert np.median(_errors(result.landmarks.positions[36:48], truth[36:48])) < 8.0
    # The geometry-only prior keeps the inner points where the deformation put them (measured
    # 4.42 mm over the 51 inner points and 1.91 mm over the eyes; 4.82 / 2.58 mm without it).
    from facereg.landmarks.evaluate import INNER_51

    assert errors[INNER_51].mean() < 4.6
    assert errors[36:48].mean() < 2.3
