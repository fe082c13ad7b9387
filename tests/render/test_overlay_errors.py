"""Landmark errors drawn on a rendered face: colour and size follow the error."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.render.overlay import render_landmark_errors
from helpers import grid_mesh


def test_error_dots_are_coloured_by_error_and_nan_is_not_drawn():
    mesh = grid_mesh(textured=False)
    points = np.array([[-40.0, 0.0, 30.0], [40.0, 0.0, 30.0], [0.0, 40.0, 30.0]])
    plain = render_landmark_errors(mesh.vertices, mesh.faces, points, [np.nan, np.nan, np.nan], size=256)
    image = render_landmark_errors(mesh.vertices, mesh.faces, points, [0.0, 10.0, np.nan], vmax_mm=10.0, size=256)
    assert image.shape == (256, 256, 3)
    changed = np.abs(image.astype(int) - plain.astype(int)).sum(axis=2) > 0
    rows, cols = np.nonzero(changed[:, : int(0.9 * 256)])      # leave out the colour bar
    left, right = cols < 128, cols >= 128
    assert left.any() and right.any()
    # magma_r: small errors pale, large ones dark; the large dot is drawn bigger.
    assert image[rows[left], cols[left]].mean() > image[rows[right], cols[right]].mean()
    assert right.sum() > left.sum()
    with pytest.raises(ValueError, match="3 points but 2 errors"):
        render_landmark_errors(mesh.vertices, mesh.faces, points, [1.0, 2.0])
