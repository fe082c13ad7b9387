"""Mouth corners at the ends of the lip colour (facereg.landmarks.mouth)."""

from __future__ import annotations

import numpy as np

from facereg.landmarks.mouth import lip_colour_corners
from facereg.schemes import IBUG68_NAMES

SKIN = (0.8, 0.6, 0.5)
LIPS = (0.7, 0.3, 0.3)


def _plane_with_lips(half_width_mm: float, skin=SKIN, lips=LIPS):
    """A flat grid (0.5 mm) in z = 0 with lip-coloured lens-shaped lips (|x| <= half_width,
    |y| <= 4 (1 - (x / half_width)^2) mm: the corners taper), and
    68 landmarks: the mouth (48-67) 50 mm wide on it, the rest 40 mm above."""
    x, y = np.meshgrid(np.arange(-50.0, 50.01, 0.5), np.arange(-40.0, 40.01, 0.5))
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    lip = np.abs(vertices[:, 1]) <= 4.0 * (1.0 - (vertices[:, 0] / half_width_mm) ** 2)
    colors = np.where(lip[:, None], lips, skin).astype(np.float64)
    positions = np.zeros((68, 3))
    positions[:48, 1] = 40.0
    positions[48] = (-25.0, 0.0, 0.0)
    positions[54] = (25.0, 0.0, 0.0)
    inner = [61, 62, 63, 65, 66, 67]
    positions[inner, 0] = np.linspace(-8.0, 8.0, 6)
    return vertices, colors, positions


def test_corners_move_out_to_the_end_of_the_lip_colour():
    vertices, colors, positions = _plane_with_lips(32.0)
    moved = lip_colour_corners(vertices, colors, positions, IBUG68_NAMES)
    assert np.allclose(moved[48], (-32.0, 0.0, 0.0), atol=0.8)
    assert np.allclose(moved[54], (32.0, 0.0, 0.0), atol=0.8)
    assert np.array_equal(moved[:48], positions[:48])
    # the lip points between follow in proportion: the inner lips 8 mm out on a 25 mm half-width
    # mouth move 7 * 8 / 25 = 2.2 mm out, the centre ones less
    shift = np.abs(moved[[61, 62, 63, 65, 66, 67], 0]) - np.abs(positions[[61, 62, 63, 65, 66, 67], 0])
    assert np.all(shift >= 0.0) and 1.5 <= shift[[0, 5]].min() and shift[[0, 5]].max() <= 3.0


def test_corners_never_move_inward_nor_without_lip_contrast_nor_for_other_schemes():
    vertices, colors, positions = _plane_with_lips(20.0)      # lips end inside the corners
    assert np.array_equal(lip_colour_corners(vertices, colors, positions, IBUG68_NAMES), positions)
    vertices, colors, positions = _plane_with_lips(32.0, lips=(0.8, 0.58, 0.5))   # no contrast
    assert np.array_equal(lip_colour_corners(vertices, colors, positions, IBUG68_NAMES), positions)
    vertices, colors, positions = _plane_with_lips(32.0)
    names = [f"p{i}" for i in range(68)]
    assert np.array_equal(lip_colour_corners(vertices, colors, positions, names), positions)


def test_a_fixed_corner_stays_and_its_side_of_the_lips_with_it():
    """The far corner of a turned head has no surface under it: the matcher puts it back on the
    deformed model afterwards, so its lip points must not follow a move that is undone (on a
    profile scan of the 210 database they moved 7-11 mm and turned the lips' base triangles
    over: 538 fold-overs in its registration, 34 without)."""
    vertices, colors, positions = _plane_with_lips(32.0)
    fixed = np.zeros(68, dtype=bool)
    fixed[54] = True
    moved = lip_colour_corners(vertices, colors, positions, IBUG68_NAMES, fixed=fixed)
    assert np.allclose(moved[48], (-32.0, 0.0, 0.0), atol=0.8)      # the free corner still moves
    assert np.array_equal(moved[54], positions[54])
    right_side = [i for i in range(49, 68) if positions[i, 0] > 0]
    assert right_side and np.array_equal(moved[right_side], positions[right_side])
    left_side = [i for i in (61, 67) if positions[i, 0] < 0]
    assert np.all(np.abs(moved[left_side, 0]) > np.abs(positions[left_side, 0]))
