"""Robust rigid alignment of an expression to its neutral: known motions recovered despite local deformation."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.animation.align import (align_expressions, robust_rigid_fit, stable_mask_from_base,
                                     stable_vertex_mask)
from facereg.geometry import transform_points


def _posed_expression(sphere, helpers, rng):
    vertices, _ = sphere
    # A "mouth" deformation of up to 18 mm on the lower quarter of the head (compact support), then a head pose.
    local = helpers.bump(vertices, (0, -80, 0), 65.0, (0, -10, 15))
    pose = helpers.pose(rng, angle_rad=0.25, shift_mm=20.0)
    return vertices + local, transform_points(vertices + local, pose), pose, local


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tukey_fit_recovers_the_pose_despite_the_moving_part(sphere, helpers, seed):
    vertices, _ = sphere
    expression, posed, pose, local = _posed_expression(sphere, helpers, seed)
    assert np.count_nonzero(np.linalg.norm(local, axis=1) > 0) > 0.1 * len(vertices)
    fit = robust_rigid_fit(posed, vertices)
    # The bump's fringe (< 0.23 mm, inside the inlier band of 4.685 x the 0.05 mm scale floor)
    # still votes a little: recovered to 0.01 mm, against ~0.3 mm for least squares.
    assert np.allclose(fit.rotation, np.linalg.inv(pose)[:3, :3], atol=1e-4)
    assert np.allclose(transform_points(posed, fit.matrix), expression, atol=0.01)
    tight = robust_rigid_fit(posed, vertices, min_scale_mm=1e-4)
    assert np.allclose(transform_points(posed, tight.matrix), expression, atol=1e-4)
    moving = np.linalg.norm(local, axis=1) > 1.0
    assert fit.weights[moving].max() == 0.0          # redescending: moved vertices get no say


def test_plain_least_squares_would_be_biased(sphere, helpers):
    vertices, _ = sphere
    _, posed, pose, _ = _posed_expression(sphere, helpers, 0)
    fit = robust_rigid_fit(posed, vertices, max_iterations=0)
    assert np.abs(fit.matrix - np.linalg.inv(pose))[:3, 3].max() > 0.5


def test_huber_is_closer_than_least_squares(sphere, helpers):
    vertices, _ = sphere
    expression, posed, pose, _ = _posed_expression(sphere, helpers, 1)
    plain = robust_rigid_fit(posed, vertices, max_iterations=0)
    huber = robust_rigid_fit(posed, vertices, estimator="huber")
    error = lambda fit: np.abs(transform_points(posed, fit.matrix) - expression).max()
    assert error(huber) < 0.5 * error(plain)


def test_a_given_mask_is_used(sphere, helpers):
    vertices, _ = sphere
    expression, posed, pose, local = _posed_expression(sphere, helpers, 2)
    upper = vertices[:, 1] > 20.0                   # "forehead and upper head" only
    fit = robust_rigid_fit(posed, vertices, mask=upper)
    assert np.allclose(transform_points(posed, fit.matrix), expression, atol=1e-6)
    assert fit.weights[~upper].max() == 0.0


def test_default_mask_avoids_the_moving_vertices_and_aligns(sphere, helpers):
    vertices, _ = sphere
    rng = np.random.default_rng(7)
    truths, posed = [], []
    for centre in [(0, -80, 0), (40, -60, 30), (-40, -60, 30)]:
        local = helpers.bump(vertices, centre, 35.0, (5, -4, 8))
        truths.append(vertices + local)
        posed.append(transform_points(vertices + local, helpers.pose(rng)))
    mask = stable_vertex_mask(vertices, np.stack(posed))
    moved = np.any([np.linalg.norm(t - vertices, axis=1) > 0 for t in truths], axis=0)
    assert not (mask & moved).any()
    aligned = align_expressions(vertices, np.stack(posed))
    assert np.allclose(aligned.vertices, np.stack(truths), atol=0.01)


def test_mask_from_base_regions():
    names = ["nose_bridge_0", "eye_right_0", "eye_left_0", "lip_outer_00", "forehead_c"]
    triangles = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 4]])
    parent = np.array([0, 0, 1, 2, 1, 2])
    assert stable_mask_from_base(names, triangles, parent).tolist() == [True, True, False, True, False, True]


def test_bad_masks_are_programming_errors(sphere):
    vertices, _ = sphere
    with pytest.raises(ValueError, match="mask must have shape"):
        robust_rigid_fit(vertices, vertices, mask=np.ones(3))
    with pytest.raises(ValueError, match="at least 3"):
        robust_rigid_fit(vertices, vertices, mask=np.eye(1, len(vertices)).ravel())
