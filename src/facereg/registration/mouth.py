"""The lip seam of a registration: the inner lip contour as two paired paths, and closing it.

The ibug68 base leaves the mouth opening as a hole bounded by the inner lip contour
(``lip_inner_0`` .. ``lip_inner_7``: corners 0 and 4, upper lip 1-3, lower lip 5-7), so no triangle
bridges an open mouth. On a closed mouth the two lips of that hole project onto the scan a
little apart (the scan's lips touch along a crease the rays reach from both sides), which shows
as a light slit between the lips. :func:`close_lip_seam` pairs the upper and lower border vertices
between the inner lip landmarks (:func:`lip_seam_paths`; the subdivision gives both the same count)
and pulls each pair onto its
midpoint's closest scan point where the lips are closed: where the inner-lip landmark pairs
(``lip_inner_1``/``7``, ``2``/``6``, ``3``/``5``, 0 at the corners), interpolated along the contour,
are closer than ``open_mm``, fully below ``closed_mm``, with a linear blend between, or where the
scan shows the lips touching (:func:`scan_contact`: rays from in front across the pair reach the lip
surface in a shallow crease, no hole, no cliff), whichever closes more; where the scan shows a hole
or a cliff between the pair, the landmarks alone decide. Automatic landmarks can put a closed
mouth's inner lip points 4-5 mm apart (the template's matched onto james: 4.6 mm), which the
landmarks alone read as open. A partly open mouth is closed near its corners only, and the topology
keeps the hole for animation (the paired vertices stay distinct). :func:`hold_partial_pairs` puts
partly pulled pairs that the fold-over repair moved apart back where that turns nothing over.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from facereg import geometry

INNER_LIP = tuple(f"lip_inner_{i}" for i in range(8))


@lru_cache(maxsize=16)
def _paths_cached(faces_bytes: bytes, upper_first: int, upper_last: int, lower_first: int, lower_last: int,
                  corners: tuple[int, int]) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    border = geometry.boundary_edges(faces)
    neighbours: dict[int, list[int]] = {}
    for a, c in border.tolist():   # the border of a mesh: a few hundred edges
        neighbours.setdefault(a, []).append(c)
        neighbours.setdefault(c, []).append(a)

    def walk(start: int, first: int, end: int) -> list[int] | None:
        path, previous, current = [start], start, first
        while current != end:
            if current in corners:
                return None
            path.append(current)
            following = [v for v in neighbours.get(current, []) if v != previous]
            if len(following) != 1 or len(path) > len(neighbours):
                return None
            previous, current = current, following[0]
        return path + [end]

    def between(start: int, end: int) -> list[int] | None:
        found = [p for p in (walk(start, v, end) for v in neighbours.get(start, [])) if p is not None]
        return found[0] if len(found) == 1 else None

    upper, lower = between(upper_first, upper_last), between(lower_first, lower_last)
    if upper is None or lower is None or len(upper) != len(lower):
        return None
    result = (np.array(upper, dtype=np.int64), np.array(lower, dtype=np.int64))
    for array in result:
        array.flags.writeable = False
    return result


def lip_seam_paths(base, faces: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    """The inner lip contour between the inner lip landmarks as paired (upper, lower) paths.

    Upper: fine border vertices from ``lip_inner_1`` through ``lip_inner_2`` to ``lip_inner_3``;
    lower: from ``lip_inner_7`` through ``lip_inner_6`` to ``lip_inner_5`` (the i-th vertex of each
    is the same position along its lip). The stretches from there to the mouth corners are not
    paired: the contour's two sides there differ in length (one runs through the inner corner
    landmark, ``lip_inner_0`` / ``lip_inner_4``) and leave a thin sliver open at each corner (zipping
    it onto one line made the corner triangles turn over in the MPEG-4 smile).

    Parameters
    ----------
    base : BaseModel
        The base the fine `faces` subdivide (needs the ``lip_inner_*`` points).
    faces : (m, 3) int
        The fine triangles.

    Returns
    -------
    (k,) int64 each, or None when the base has no inner lip contour.
    """
    names = list(base.point_names)
    if not all(name in names for name in INNER_LIP):
        return None
    index = [names.index(name) for name in INNER_LIP]
    return _paths_cached(np.ascontiguousarray(faces, dtype=np.int64).tobytes(), index[1], index[3], index[7],
                         index[5], (index[0], index[4]))


def seam_gaps(vertices: NDArray, paths) -> NDArray[np.float64]:
    """(k,) distance (mm) between the paired upper and lower inner-lip vertices."""
    upper, lower = paths
    return np.linalg.norm(vertices[upper] - vertices[lower], axis=1)


def scan_contact(scan_mesh, vertices: NDArray, faces: NDArray, paths, *, samples: int = 9, closed_mm: float = 2.0,
                 open_mm: float = 3.0) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """How far the scan shows the lips touching between each upper/lower inner-lip pair.

    Rays cast from in front (along the pair's mean vertex normal, from 3 mm out) at `samples`
    points of the segment between the two vertices: where the lips touch, every ray hits the
    scan's lip surface just behind the segment (the crease, under ~1 mm deep); where the mouth is
    open, rays miss (the scan's mouth opening is a hole), hit a triangle on the scan's border, or
    reach the teeth or the mouth's inside behind the gap, as deep next to the lips as in the middle
    (a cliff, not a crease: the rays next to each vertex over half the deepest on average; teeth
    1-3 mm behind an open mouth's lips on the synthetic disgust scans). The largest depth gives the
    contact: 1 up to `closed_mm`, 0 from `open_mm`, linear between; 0 where a ray misses or hits
    the scan's border, or on a cliff (then `hole` too).

    Parameters
    ----------
    scan_mesh : FaceMesh
        The scan (mm).
    vertices : (n, 3) float
        The registration's vertices (mm).
    faces : (m, 3) int
        The fine triangles (for the vertex normals).
    paths : (upper, lower)
        From :func:`lip_seam_paths`.

    Returns
    -------
    contact : (k,) float in [0, 1], per pair.
    hole : (k,) bool, the pairs with a ray that missed or hit the scan's border.
    """
    upper, lower = paths
    normals = geometry.vertex_normals(vertices, faces)
    direction = geometry.normalize_rows(normals[upper] + normals[lower])
    t = np.linspace(0.0, 1.0, samples + 2)[1:-1]
    points = vertices[upper][:, None] * (1.0 - t)[None, :, None] + vertices[lower][:, None] * t[None, :, None]
    origin = points + 3.0 * direction[:, None]
    rays = scan_mesh.cast_rays(origin.reshape(-1, 3), np.repeat(-direction, samples, axis=0))
    border = scan_mesh.boundary_vertex_mask
    on_border = np.zeros(len(rays.hit), dtype=bool)
    on_border[rays.hit] = border[scan_mesh.faces[rays.face_index[rays.hit]]].any(axis=1)
    hole = (~rays.hit | on_border).reshape(len(upper), samples).any(axis=1)
    profile = np.where(rays.hit, rays.distance_mm - 3.0, np.inf).reshape(len(upper), samples)
    depth = profile.max(axis=1)
    # touching lips meet in a crease, deepest in the middle and rising to each lip (the samples next
    # to the vertices under a third of the deepest); an open mouth shows the teeth or its inside
    # across the whole gap, about as deep next to the lips as in the middle (a cliff at the lip edge)
    with np.errstate(invalid="ignore"):
        cliff = (depth > 0.5) & (0.5 * (profile[:, 0] + profile[:, -1]) > 0.5 * depth)
    hole |= cliff
    contact = np.clip((open_mm - depth) / max(open_mm - closed_mm, 1e-9), 0.0, 1.0)
    contact[hole] = 0.0
    # a median over three neighbouring pairs: one pair alone (a hair-thin slit of the scan between
    # touching lips, a lone ray through a crease) does not decide
    return _median3(contact), _median3(hole.astype(np.float64)) > 0.5


def _median3(values: NDArray) -> NDArray[np.float64]:
    if len(values) < 3:
        return np.asarray(values, dtype=np.float64)
    padded = np.concatenate([values[:1], values, values[-1:]]).astype(np.float64)
    return np.median(np.stack([padded[:-2], padded[1:-1], padded[2:]]), axis=0)


def hold_partial_pairs(scan_mesh, repaired, held, pairs: NDArray, faces: NDArray, parent_normals: NDArray):
    """Put partly pulled seam pairs the fold-over repair moved apart back where the seam closing left them.

    A pair goes back (both vertices, with their scan triangle, barycentric and flags) where the
    repair widened its gap and the move back turns no triangle around either vertex over against
    its fold reference (tried together, then without the pairs next to a new fold, until none);
    the pairs that cannot go all the way back go 3/4, 1/2 or 1/4 of the way (and onto the scan's
    closest point).

    Parameters
    ----------
    scan_mesh : FaceMesh
        The scan (mm).
    repaired, held : (vertices, face, bary, status)
        The registration after the repair, and as the seam closing left it.
    pairs : (k, 2) int
        The partly pulled (upper, lower) pairs.
    faces : (m, 3) int
        The fine triangles.
    parent_normals : (m, 3) float
        Each fine triangle's fold reference normal (:func:`facereg.registration.quality.fold_reference_normals`
        of its base triangle).

    Returns
    -------
    vertices, face, bary, status : new arrays.
    """
    result = tuple(np.array(a, copy=True) for a in repaired)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if not len(pairs):
        return result
    vertices, held_vertices = result[0], held[0]
    widened = (np.linalg.norm(vertices[pairs[:, 0]] - vertices[pairs[:, 1]], axis=1)
               > np.linalg.norm(held_vertices[pairs[:, 0]] - held_vertices[pairs[:, 1]], axis=1) + 1e-6)
    pairs = pairs[widened]
    if not len(pairs):
        return result
    around = np.flatnonzero(np.isin(faces, pairs.ravel()).any(axis=1))
    local = faces[around]

    def folded(points):
        normals = geometry.face_normals_unnormalized(points, local)
        return np.einsum("ij,ij->i", normals, parent_normals[around]) < 0

    before = folded(vertices)
    current = vertices.copy()
    for fraction in (1.0, 0.75, 0.5, 0.25):
        trying = pairs
        while len(trying):
            chosen = trying.ravel()
            trial = current.copy()
            trial[chosen] += fraction * (held_vertices[chosen] - current[chosen])
            if fraction < 1.0:
                trial[chosen] = scan_mesh.closest_points(trial[chosen]).points
            new = folded(trial) & ~before
            if not new.any():
                break
            trying = trying[~np.isin(trying, local[new].ravel()).any(axis=1)]
        if not len(trying):
            continue
        chosen = trying.ravel()
        if fraction == 1.0:
            for array, source in zip(result, held):
                array[chosen] = source[chosen]
        else:
            closest = scan_mesh.closest_points(trial[chosen])
            result[0][chosen], result[1][chosen] = closest.points, closest.face_index
            result[2][chosen] = closest.barycentric
        current[chosen] = result[0][chosen]
        pairs = pairs[~np.isin(pairs, chosen).any(axis=1)]
        if not len(pairs):
            break
    return result


def close_lip_seam(scan_mesh, vertices: NDArray, face: NDArray, bary: NDArray, status: NDArray, paths, *,
                   base_count: int, closed_mm: float = 1.5, open_mm: float = 3.0, projected_flag=np.uint8(1),
                   outside_flag=np.uint8(4), faces: NDArray | None = None, reach_mm: float = 5.0
                   ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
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
    faces : (m, 3) int, optional
        The fine triangles: with them the scan decides too (:func:`scan_contact`); without, the
        landmarks alone.
    reach_mm : float
        The scan closes pairs whose landmarks are up to `reach_mm` apart (0.5 mm blend beyond):
        automatic landmarks on a closed mouth are a few mm apart (james 4.6 mm), while on an open
        mouth whose registered contour landed on the teeth (synthetic disgust, 5.7-7.2 mm) the teeth
        look like touching lips.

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
    if faces is not None:
        contact, hole = scan_contact(scan_mesh, vertices, faces, paths)
        contact = contact * np.clip((reach_mm + 0.5 - opening) / 0.5, 0.0, 1.0)
        weight = np.where(hole, weight, np.maximum(weight, contact))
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
