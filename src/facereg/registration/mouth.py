"""The lip seam of a registration: the inner lip contour as two paired paths, and closing it.

The ibug68 base leaves the mouth opening as a hole bounded by the inner lip contour
(``lip_inner_0`` .. ``lip_inner_7``: corners 0 and 4, upper lip 1-3, lower lip 5-7), so no triangle
bridges an open mouth. On a closed mouth the two lips of that hole project onto the scan a
little apart (the scan's lips touch along a crease the rays reach from both sides), which shows
as a light slit between the lips and a light wedge at each mouth corner.
:func:`close_lip_seam` pairs the upper and lower border vertices (the i-th vertex from the right
corner on each lip; the subdivision gives both paths the same count) and pulls each pair onto its
midpoint's closest scan point where the lips are closed: where the inner-lip landmark pairs
(``lip_inner_1``/``7``, ``2``/``6``, ``3``/``5``, 0 at the corners), interpolated along the contour,
are closer than ``open_mm``, fully below ``closed_mm``, with a linear blend between. A partly open
mouth is closed near its corners only, and the topology keeps the hole for animation (the paired
vertices stay distinct).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from facereg import geometry

INNER_LIP = tuple(f"lip_inner_{i}" for i in range(8))


@lru_cache(maxsize=16)
def _paths_cached(faces_bytes: bytes, corner_right: int, upper_next: int, corner_left: int, lower_next: int
                  ) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    border = geometry.boundary_edges(faces)
    neighbours: dict[int, list[int]] = {}
    for a, c in border.tolist():   # the border of a mesh: a few hundred edges
        neighbours.setdefault(a, []).append(c)
        neighbours.setdefault(c, []).append(a)

    def walk(first: int) -> list[int] | None:
        path, previous, current = [corner_right], corner_right, first
        while current != corner_left:
            path.append(current)
            following = [v for v in neighbours.get(current, []) if v != previous]
            if len(following) != 1 or len(path) > len(neighbours):
                return None
            previous, current = current, following[0]
        return path + [corner_left]

    paths = [walk(v) for v in neighbours.get(corner_right, [])]
    paths = [p for p in paths if p is not None]
    upper = [p for p in paths if upper_next in p and lower_next not in p]
    lower = [p for p in paths if lower_next in p and upper_next not in p]
    if len(upper) != 1 or len(lower) != 1 or len(upper[0]) != len(lower[0]):
        return None
    result = (np.array(upper[0], dtype=np.int64), np.array(lower[0], dtype=np.int64))
    for array in result:
        array.flags.writeable = False
    return result


def lip_seam_paths(base, faces: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    """The inner lip contour as (upper, lower) paths of fine vertex indices from corner to corner.

    Parameters
    ----------
    base : BaseModel
        The base the fine `faces` subdivide (needs the ``lip_inner_*`` points).
    faces : (m, 3) int
        The fine triangles.

    Returns
    -------
    (k,) int64 each, both starting at ``lip_inner_0`` and ending at ``lip_inner_4``, or None when
    the base has no inner lip contour.
    """
    names = list(base.point_names)
    if not all(name in names for name in INNER_LIP):
        return None
    index = [names.index(name) for name in INNER_LIP]
    return _paths_cached(np.ascontiguousarray(faces, dtype=np.int64).tobytes(), index[0], index[1], index[4],
                         index[7])


def seam_gaps(vertices: NDArray, paths) -> NDArray[np.float64]:
    """(k,) distance (mm) between the paired upper and lower inner-lip vertices."""
    upper, lower = paths
    return np.linalg.norm(vertices[upper] - vertices[lower], axis=1)


def close_lip_seam(scan_mesh, vertices: NDArray, face: NDArray, bary: NDArray, status: NDArray, paths, *,
                   base_count: int, closed_mm: float = 1.5, open_mm: float = 3.0, projected_flag=np.uint8(1),
                   outside_flag=np.uint8(4)) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Pull paired inner-lip vertices together where the lips touch (see the module notes).

    Parameters
    ----------
    scan_mesh : FaceMesh
        The scan (mm).
    vertices, face, bary, status : (n, 3) float, (n,) int, (n, 3) float, (n,) uint8
        The registration (vertices in mm; scan triangle + barycentric per vertex; flags).
    paths : (upper, lower)
        From :func:`lip_seam_paths`.
    base_count : int
        The first `base_count` vertices are base points (the inner lip landmarks among them).
    closed_mm, open_mm : float
        Where the lips' landmarks (interpolated along the contour) are closer than `closed_mm`
        the pairs meet; farther than `open_mm` they stay; linear in between.

    Returns
    -------
    vertices, face, bary, status : new arrays.
    """
    upper, lower = paths
    vertices, face, bary, status = vertices.copy(), face.copy(), bary.copy(), status.copy()
    gap = seam_gaps(vertices, paths)
    # Openness from the base points on the contour (the landmarks, placed on the seam of a closed
    # mouth), interpolated along it: mid-edge vertices of a closed mouth bulge onto their own lip
    # (up to ~4 mm apart), which is the slit to close, not an opening.
    on_base = np.flatnonzero((upper < base_count) & (lower < base_count))
    if len(on_base) >= 2:
        opening = np.interp(np.arange(len(upper)), on_base, gap[on_base])
    else:
        opening = gap
    weight = np.clip((open_mm - opening) / max(open_mm - closed_mm, 1e-9), 0.0, 1.0)
    weight[[0, -1]] = 0.0    # the corners are one vertex on both paths
    if len(on_base) >= 3:
        # Taper to 0 at the corners over the first base edge: there the lips meet at a thin corner
        # triangle, which any pull turns over.
        ramp = np.interp(np.arange(len(upper)), [0, on_base[1], on_base[-2], len(upper) - 1],
                         [0.0, 1.0, 1.0, 0.0])
        weight *= ramp
    pull = weight > 0
    if not pull.any():
        return vertices, face, bary, status
    u, lo, w = upper[pull], lower[pull], weight[pull][:, None]
    midpoint = 0.5 * (vertices[u] + vertices[lo])
    closest = scan_mesh.closest_points(midpoint)
    on_scan = closest.distance_mm <= np.maximum(gap[pull], 0.5)
    meet = np.where(on_scan[:, None], closest.points, midpoint)
    for side in (u, lo):
        moved = (1.0 - w) * vertices[side] + w * meet
        partial = (w[:, 0] < 1.0) & on_scan
        if partial.any():   # a partly pulled vertex goes back onto the scan
            moved[partial] = scan_mesh.closest_points(moved[partial]).points
        again = scan_mesh.closest_points(moved)
        vertices[side] = moved
        face[side], bary[side] = again.face_index, again.barycentric
        status[side] = np.where(on_scan, projected_flag, outside_flag).astype(np.uint8)
    return vertices, face, bary, status


#: Per inner mouth corner: its outer corner, the two points whose directions from the outer corner
#: bound the wedge the inner corner must lie in, and the base triangles that must face outwards.
_CORNERS = {"lip_inner_0": ("lip_outer_00", ("lip_outer_01", "lip_inner_7"),
                            (("lip_outer_00", "lip_inner_0", "lip_outer_01"),
                             ("lip_outer_00", "lip_inner_7", "lip_inner_0"),
                             ("lip_outer_01", "lip_inner_0", "lip_inner_1"))),
            "lip_inner_4": ("lip_outer_06", ("lip_inner_3", "lip_outer_07"),
                            (("lip_outer_06", "lip_inner_3", "lip_inner_4"),
                             ("lip_outer_06", "lip_inner_4", "lip_outer_07"),
                             ("lip_outer_07", "lip_inner_4", "lip_inner_5")))}


def unfold_mouth_corners(base, points: NDArray, scan_mesh, *, distances_mm=(2.0, 3.0, 4.0, 5.0)
                         ) -> tuple[NDArray, NDArray[np.bool_]]:
    """Move an inner mouth corner into its outer corner's wedge where the corner triangles turn over.

    The inner and outer mouth corners lie within a few millimetres of each other, so the base
    triangles between them are slivers that turn over when the inner corner lands a hair outside
    the wedge its outer corner makes with the lips (every fine triangle inside then is a fold-over).
    Such an inner corner is moved onto that wedge's bisector, at its own distance from the outer
    corner but at least 2 mm (then 3, 4, 5 mm until its triangles face the same way as the lip
    strips), and put on the scan by closest point. A corner whose triangles face outwards stays.

    Parameters
    ----------
    base : BaseModel
    points : (b, 3) float
        Base points on the scan (mm).
    scan_mesh : FaceMesh

    Returns
    -------
    points : (b, 3) float64, a new array
    moved : (b,) bool, the base points that moved
    """
    names = list(base.point_names)
    points = np.array(points, dtype=np.float64)
    moved = np.zeros(len(points), dtype=bool)
    needed = {name for corner, (outer, rays, triangles) in _CORNERS.items()
              for triangle in triangles for name in triangle}
    triangle_set = {tuple(t) for t in np.asarray(base.triangles).tolist()}
    if not needed <= set(names):
        return points, moved
    regions = np.array(base.regions)
    lips = np.asarray(base.triangles)[regions == "lips"]
    reference = geometry.face_normals_unnormalized(points, lips).sum(axis=0)
    for corner, (outer, rays, triangles) in _CORNERS.items():
        index = np.array([[names.index(n) for n in triangle] for triangle in triangles])
        if not all(any(tuple(np.roll(t, k)) in triangle_set for k in range(3)) for t in index.tolist()):
            continue   # not this base's corner triangulation
        c, o = names.index(corner), names.index(outer)

        def facing(candidate):
            trial = points.copy()
            trial[c] = candidate
            return bool((geometry.face_normals_unnormalized(trial, index) @ reference > 0).all())

        if facing(points[c]):
            continue
        directions = [points[names.index(r)] - points[o] for r in rays]
        bisector = geometry.normalize_rows(sum(geometry.normalize_rows(d[None]) for d in directions))[0]
        own = float(np.linalg.norm(points[c] - points[o]))
        for distance in distances_mm:
            candidate = points[o] + max(own, distance) * bisector
            candidate = scan_mesh.closest_points(candidate[None]).points[0]
            if facing(candidate):
                points[c] = candidate
                moved[c] = True
                break
    return points, moved


def corner_triangles(base) -> NDArray[np.int64]:
    """Indices of the base triangles between the inner and outer mouth corners (thin slivers)."""
    names = list(base.point_names)
    if not all(name in names for name in ("lip_outer_00", "lip_outer_06", "lip_inner_0", "lip_inner_4")):
        return np.zeros(0, dtype=np.int64)
    outer = {names.index("lip_outer_00"), names.index("lip_outer_06")}
    inner = {names.index("lip_inner_0"), names.index("lip_inner_4")}
    triangles = np.asarray(base.triangles)
    chosen = [i for i, t in enumerate(triangles.tolist()) if outer & set(t) and inner & set(t)]
    return np.array(chosen, dtype=np.int64)


def flatten_corner_slivers(scan_mesh, vertices: NDArray, face: NDArray, bary: NDArray, status: NDArray,
                           topology, base, *, on_scan_mm: float = 0.5, projected_flag=np.uint8(1),
                           outside_flag=np.uint8(4)):
    """Put the fine vertices of the mouth-corner slivers (:func:`corner_triangles`) on the flat
    sliver, flagged OUTSIDE (not on the scan), so they are never flipped against it; a vertex
    within `on_scan_mm` of the scan goes to its closest scan point, flagged PROJECTED. Only slivers
    where the projection turned a fine triangle over are flattened.

    Projection onto the scan (along interpolated normals, and also tried: along the sliver's own
    normal) folds these 1-3 mm wide triangles at the lip commissure crease; flat they deviate from
    the scan by a fraction of a millimetre.

    Returns new (vertices, face, bary, status) and the (n,) mask of the flattened vertices.
    """
    slivers = corner_triangles(base)
    vertices, face, bary, status = vertices.copy(), face.copy(), bary.copy(), status.copy()
    flattened = np.zeros(len(vertices), dtype=bool)
    if not len(slivers):
        return vertices, face, bary, status, flattened
    b = topology.base_count
    triangles = np.asarray(base.triangles)
    # only slivers where the projection folded a fine triangle (on smooth surfaces none does)
    fine_faces = np.asarray(topology.faces)
    fine = geometry.face_normals_unnormalized(vertices, fine_faces)
    parent = geometry.face_normals_unnormalized(vertices[:b], triangles)[topology.face_parent]
    folded = np.einsum("ij,ij->i", fine, parent) < 0
    slivers = np.array([t for t in slivers if folded[topology.face_parent == t].any()], dtype=np.int64)
    inside = np.isin(topology.vertex_parent_face, slivers)
    inside[:b] = False
    index = np.flatnonzero(inside)
    if not len(index):
        return vertices, face, bary, status, flattened
    parent = topology.vertex_parent_face[index]
    corners = vertices[triangles[parent]]                      # (k, 3, 3)
    flat = np.einsum("kj,kjd->kd", topology.vertex_barycentric[index], corners)
    closest = scan_mesh.closest_points(flat)
    on_scan = closest.distance_mm <= on_scan_mm   # the scan is flat there to that precision
    vertices[index] = np.where(on_scan[:, None], closest.points, flat)
    face[index], bary[index] = closest.face_index, closest.barycentric
    status[index] = np.where(on_scan, projected_flag, outside_flag).astype(np.uint8)
    flattened[index] = True
    return vertices, face, bary, status, flattened
