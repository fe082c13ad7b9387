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

Beside a closed seam, from its ends to the outer mouth corners, the opening's border runs along two
stretches of different lengths (:func:`corner_stretches`) with a sliver of opening between them:
1.1-1.2 mm wide on the template, the white slits at its mouth corners. :func:`close_corner_slivers`
lays the shorter stretch onto the longer by arc length, the move spread over 8 rings of its lip and
kept on the scan; a corner that keeps a fold-over after the repair is registered again without
it. Background pixels in a 13 mm window at the right / left corner, rendered from the front: the
template 596 / 669 -> 3 / 19, james 2 / 78 -> 8 / 2; 21 synthetic scans: fold-overs 24 -> 24
(s01 anger's right corner, 2.2 mm wide, stays open), normal jumps 101.8 -> 100.9 per scan; about
+0.03 s CPU per registration.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from facereg import geometry

INNER_LIP = tuple(f"lip_inner_{i}" for i in range(8))


def _border_walk(neighbours: dict[int, list[int]], start: int, first: int, end: int, stop) -> list[int] | None:
    """The border vertices from `start` through its neighbour `first` to `end` (both ends included),
    or None where the walk meets a vertex of `stop` or a branch before `end`."""
    path, previous, current = [start], start, first
    while current != end:
        if current in stop:
            return None
        path.append(current)
        following = [v for v in neighbours.get(current, []) if v != previous]
        if len(following) != 1 or len(path) > len(neighbours):
            return None
        previous, current = current, following[0]
    return path + [end]


def _border_walks(neighbours: dict[int, list[int]], start: int, end: int, stop) -> list[list[int]]:
    """Every :func:`_border_walk` from `start` (one per border neighbour) that reaches `end`."""
    walks = (_border_walk(neighbours, start, first, end, stop) for first in neighbours.get(start, []))
    return [path for path in walks if path is not None]


@lru_cache(maxsize=16)
def _paths_cached(faces_bytes: bytes, upper_first: int, upper_last: int, lower_first: int, lower_last: int,
                  corners: tuple[int, int]) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    neighbours = geometry.border_neighbours(faces)

    def between(start: int, end: int) -> list[int] | None:
        found = _border_walks(neighbours, start, end, corners)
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
    landmark, ``lip_inner_0`` / ``lip_inner_4``; zipping them pairwise made the corner triangles turn
    over in the MPEG-4 smile); :func:`close_corner_slivers` lays the shorter onto the longer.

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


#: (upper inner-lip landmark, lower inner-lip landmark, outer corner) of each mouth corner.
CORNERS = (("lip_inner_1", "lip_inner_7", "lip_outer_00"), ("lip_inner_3", "lip_inner_5", "lip_outer_06"))


@lru_cache(maxsize=16)
def _corner_stretches_cached(faces_bytes: bytes, ends: tuple[tuple[int, int, int], ...], base_count: int):
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    neighbours = geometry.border_neighbours(faces)

    def walk(start: int, end: int, avoid: int) -> list[int] | None:
        found = _border_walks(neighbours, start, end, (avoid,))
        return min(found, key=len) if found else None

    stretches = []
    for upper_landmark, lower_landmark, outer in ends:
        upper, lower = walk(upper_landmark, outer, lower_landmark), walk(lower_landmark, outer, upper_landmark)
        if upper is None or lower is None:
            return None
        # the stretch through the inner corner landmark (a base point inside it) stays, the other moves
        inner_upper = any(v < base_count for v in upper[1:-1])
        inner_lower = any(v < base_count for v in lower[1:-1])
        if inner_upper == inner_lower:
            return None
        held, moving = (upper, lower) if inner_upper else (lower, upper)
        stretches.append((np.array(held, dtype=np.int64), np.array(moving, dtype=np.int64)))
    return tuple(stretches)


def corner_stretches(base, faces: NDArray) -> tuple[tuple[NDArray[np.int64], NDArray[np.int64]], ...] | None:
    """The mouth opening's border between the paired seam and each outer mouth corner.

    At the subject's right corner the opening's border runs from ``lip_inner_1`` through the inner
    corner ``lip_inner_0`` to the outer corner ``lip_outer_00`` above, and straight from
    ``lip_inner_7`` to ``lip_outer_00`` below (at the left corner the other way round): two
    stretches of different lengths that :func:`lip_seam_paths` does not pair, with a thin sliver of
    opening between them.

    Returns
    -------
    ((held, moving), (held, moving)) : per corner (right, left), the border vertices (int64, from
    the inner-lip landmark to the outer corner) of the stretch through the inner corner landmark
    and of the other one; or None when the base has no such corners.
    """
    names = list(base.point_names)
    if not all(name in names for corner in CORNERS for name in corner):
        return None
    ends = tuple(tuple(names.index(name) for name in corner) for corner in CORNERS)
    return _corner_stretches_cached(np.ascontiguousarray(faces, dtype=np.int64).tobytes(), ends,
                                    base.point_count)


def _arc_fraction(points: NDArray) -> NDArray[np.float64]:
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return length / max(length[-1], 1e-12)


def close_corner_slivers(scan_mesh, vertices: NDArray, face: NDArray, bary: NDArray, status: NDArray,
                         stretches, faces: NDArray, *, base_count: int, rings: int = 8,
                         skip: tuple[int, ...] = (), projected_flag=np.uint8(1)):
    """Lay each closed corner's moving stretch onto its held one, the pull spread over its lip.

    Where the seam met at the stretches' first vertices (the inner-lip landmark pair pulled onto
    one point by :func:`close_lip_seam`), the moving stretch's vertex at arc-length fraction t goes
    to the held stretch's point at the same fraction: the sliver of opening between them closes.
    The move fades over a band of `rings` rings around the moving stretch (a bi-harmonic extension
    of the stretch's move, zero beyond the band, on the other border vertices and on base points),
    and the band's other vertices go onto their closest scan points. The fold-over repair then
    holds the laid stretch; ``register`` registers a corner again without laying it when a fold is
    left in its band.

    Parameters
    ----------
    scan_mesh : FaceMesh
        The scan (mm).
    vertices, face, bary, status : (n, 3) float, (n,) int, (n, 3) float, (n,) uint8
        The registration after :func:`close_lip_seam`.
    stretches : from :func:`corner_stretches`.
    faces : (m, 3) int
        The fine triangles.
    base_count : int
        The first `base_count` vertices are base points (they stay).
    skip : tuple of int
        Corners (indices into `stretches`) to leave as they are.

    Returns
    -------
    (vertices, face, bary, status), laid, bands : the new arrays, the (n,) bool mask of the laid
    stretches' vertices (to hold in the fold-over repair), and per laid corner (its index, the (k,)
    triangles around its band).
    """
    vertices, face, bary, status = vertices.copy(), face.copy(), bary.copy(), status.copy()
    n = len(vertices)
    border = np.zeros(n, dtype=bool)
    border[geometry.boundary_edges(faces).ravel()] = True
    laid = np.zeros(n, dtype=bool)
    bands = []
    for corner, (held, moving) in enumerate(stretches):
        if corner in skip or len(moving) < 3 or not np.array_equal(vertices[held[0]], vertices[moving[0]]):
            continue   # nothing between the ends, or the seam is open there (an open mouth keeps its corners)
        held_t = _arc_fraction(vertices[held])
        inner = moving[1:-1]   # the ends are already shared (seam point, outer corner)
        targets = np.column_stack([np.interp(_arc_fraction(vertices[moving])[1:-1], held_t, vertices[held][:, k])
                                   for k in range(3)])
        region, move, around = _corner_band(vertices, faces, inner, targets - vertices[inner], border, base_count,
                                            rings)
        vertices[region] += move
        vertices[inner] = targets   # exactly on the held stretch
        off = region[~np.isin(region, inner)]
        closest = scan_mesh.closest_points(vertices[np.concatenate([off, inner])])
        vertices[off] = closest.points[:len(off)]   # the band onto the scan, the stretch kept where laid
        face[off], bary[off] = closest.face_index[:len(off)], closest.barycentric[:len(off)]
        face[inner], bary[inner] = closest.face_index[len(off):], closest.barycentric[len(off):]
        status[region] = projected_flag
        laid[inner] = True
        bands.append((corner, around))
    return (vertices, face, bary, status), laid, bands


def _corner_band(vertices, faces, inner, step, border, base_count, rings):
    """The band of `rings` rings around a corner's moving stretch and its move (the stretch's
    `step`, bi-harmonically extended, zero beyond the band, on other border vertices and base points)."""
    import scipy.sparse

    from facereg._imports import import_igl

    igl = import_igl()

    n = len(vertices)
    band = np.zeros(n, dtype=bool)
    band[inner] = True
    for _ in range(rings):
        band[faces[geometry.corner_any(band, faces)].ravel()] = True
    band &= ~border
    band[inner] = True   # the moving stretch is on the border itself
    band[:base_count] = False
    around = np.flatnonzero(geometry.corner_any(band, faces))
    local = np.unique(faces[around])
    index = np.full(n, -1)
    index[local] = np.arange(len(local))
    laplacian = geometry.uniform_laplacian(geometry.vertex_adjacency(index[faces[around]], len(local)))
    energy = (laplacian.T @ laplacian + 1e-9 * scipy.sparse.identity(len(local))).tocsc()
    known = np.flatnonzero(~band[local] | np.isin(local, inner))
    given = np.zeros((len(local), 3))
    given[index[inner]] = step
    spread = igl.min_quad_with_fixed(energy, np.zeros((len(local), 3)), known, given[known], pd=True)
    region = np.flatnonzero(band)
    return region, spread[index[region]], around
