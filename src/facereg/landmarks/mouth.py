"""Mouth corners put at the lateral ends of the input's lip colour (an expression's own mouth).

The deformation of the model onto the input (point-to-plane, :func:`facereg.landmarks.align.deform_model`)
has no signal along a smooth surface, so a smile's stretched mouth keeps most of the model's width:
on the widened synthetic database (protocol II, neutral -> joy, 32 people) the found mouth was 47-57
mm wide against 58-73 mm, its corners 4-13 mm inside and 1-5 mm below the true ones (the structural
matching's 4 mm gate and its prior do not reach them). Where the input has real colour, the lips
are redder than the skin around them, and a mouth corner is where the lip colour ends:
:func:`lip_colour_corners` moves each mouth corner to the lip-coloured input vertex farthest out
along the mouth's axis within `search_radius_mm` of it, and the lip points between follow.

Measured (bench/landmarks_wide_analysis.py): see :mod:`facereg.landmarks.match` ("Mouth corners
from the lip colour").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: iBUG-68 mouth: outer corners, inner-lip points (on the lips whatever the expression).
_CORNERS = (48, 54)
_INNER_LIPS = (61, 62, 63, 65, 66, 67)
_BETWEEN = (49, 50, 51, 52, 53, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67)
SEARCH_RADIUS_MM = 12.0
MIN_OUTWARD_MM = 1.0    # a corner moves only when the lip colour reaches this much farther out
MIN_CONTRAST = 0.12     # skin minus lip green/red ratio below which the colour is not trusted


def _redness(colors: NDArray) -> NDArray[np.float64]:
    """Green/red ratio per colour (n, 3): lower is redder (lips), ~independent of brightness."""
    return colors[:, 1] / np.maximum(colors[:, 0], 1e-3)


def lip_colour_corners(vertices: ArrayLike, colors: ArrayLike, positions: ArrayLike, names, *,
                       search_radius_mm: float = SEARCH_RADIUS_MM, tree=None,
                       fixed: ArrayLike | None = None) -> NDArray[np.float64]:
    """`positions` (68, 3) mm with the mouth corners (iBUG 48, 54) moved to the lateral ends of the
    lip colour; unchanged when the names are not iBUG-68's or the lips are not redder than the skin.

    Parameters
    ----------
    vertices : (n, 3) mm
        Input surface vertices (the points the corners may move to).
    colors : (n, 3) float in [0, 1]
        Real RGB colour per vertex (blurred, as :func:`facereg.attributes.vertex_colors`).
    positions : (68, 3) mm
        Found landmarks on that surface (same frame).
    names : sequence of str
        Landmark names (the iBUG-68 scheme's, else nothing is done).
    search_radius_mm : float
        How far a corner may move.
    tree : scipy.spatial.cKDTree, optional
        Of `vertices` (built when not given).
    fixed : (68,) bool, optional
        Landmarks that stay (pinned, or with no surface under them: the far corner of a turned
        head); a side whose corner stays keeps its lip points too.

    Lip colour: green/red ratio below the midpoint of the lips' (median within 2 mm of the inner-lip
    points 61-63, 65-67) and the skin's (median over vertices 12-20 mm from the mouth's centre
    line, below the nose). A corner moves to the mean of the 3 lip-coloured vertices within the
    radius that lie farthest out along the corner-to-corner axis, when that is more than 1 mm
    farther out than it was (never inward). The other mouth points (49-53, 55-67) then move by
    their side's corner shift times their distance out from the mouth's centre over half its
    width (clipped to 1), to the nearest vertex.
    """
    from facereg.schemes import IBUG68_NAMES

    positions = np.asarray(positions, dtype=np.float64)
    if tuple(names) != tuple(IBUG68_NAMES):
        return positions
    vertices = np.asarray(vertices, dtype=np.float64)
    ratio = _redness(np.asarray(colors, dtype=np.float64))
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(vertices)
    left, right = positions[_CORNERS[0]], positions[_CORNERS[1]]
    axis = right - left
    width = float(np.linalg.norm(axis))
    if width < 1e-6:
        return positions
    axis /= width
    centre = 0.5 * (left + right)
    lips = np.unique(np.concatenate(tree.query_ball_point(positions[list(_INNER_LIPS)], 2.0)).astype(np.int64))
    around = np.asarray(tree.query_ball_point(centre, 0.5 * width + 20.0), dtype=np.int64)
    if len(lips) < 3 or len(around) < 10:
        return positions
    # skin: 12-20 mm from the segment between the corners (not the lips, not far on the face)
    rel = vertices[around] - left
    along = np.clip(rel @ axis, 0.0, width)
    off_line = np.linalg.norm(rel - along[:, None] * axis, axis=1)
    skin = around[(off_line >= 12.0) & (off_line <= 20.0)]
    if len(skin) < 10:
        return positions
    lip_value, skin_value = float(np.median(ratio[lips])), float(np.median(ratio[skin]))
    if skin_value - lip_value < MIN_CONTRAST:
        return positions
    threshold = 0.5 * (lip_value + skin_value)
    out = positions.copy()
    fixed = np.zeros(len(positions), dtype=bool) if fixed is None else np.asarray(fixed, dtype=bool)
    for index, sign in zip(_CORNERS, (-1.0, 1.0)):
        if fixed[index]:
            continue
        near = np.asarray(tree.query_ball_point(positions[index], search_radius_mm), dtype=np.int64)
        near = near[ratio[near] < threshold]
        if len(near) < 3:
            continue
        outward = sign * ((vertices[near] - centre) @ axis)
        far = near[np.argsort(outward)[-3:]]
        corner = vertices[far].mean(axis=0)
        # only outward: pressed lips (anger) thin their colour before the corner, and a mouth the
        # deformation did not stretch enough is what this corrects
        if sign * float((corner - positions[index]) @ axis) > MIN_OUTWARD_MM:
            out[index] = corner
    # the lip points between follow their side's corner in proportion to how far out they are
    between = np.asarray(_BETWEEN)
    lateral = (positions[between] - centre) @ axis
    corner = np.where(lateral > 0, _CORNERS[1], _CORNERS[0])
    fraction = np.clip(np.abs(lateral) / (0.5 * width), 0.0, 1.0)
    shift = fraction[:, None] * (out[corner] - positions[corner])
    moving = (np.abs(shift).sum(axis=1) > 0) & ~fixed[between]
    if moving.any():
        moved = positions[between[moving]] + shift[moving]
        out[between[moving]] = vertices[tree.query(moved)[1]]
    return out
