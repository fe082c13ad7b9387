"""Mesh quality of registrations: fold-over repair and a quality report.

Fold-over repair (:func:`untangle`). Projection along normals lands neighbouring vertices on
different sides of a crease (nostrils, lip corners, a scan's rim, a crumpled forehead border), so
some fine triangles turn over. The repair works on the flipped neighbourhoods only: the vertices of
flipped triangles and a ring or more around them (base points stay fixed; vertices of the mesh
border, e.g. the inner lip contour, slide along the border only) are smoothed by the umbrella
Laplacian, which untangles a patch held by its rim, and then put back on
the scan along the smoothed patch's normals (the same ray rule as the registration: nearest hit
within the bound on a triangle facing the same way, else the closest non-border point, else the
vertex stays off the scan with the OUTSIDE flag). This repeats, with the neighbourhood growing
every few rounds, until no triangle is flipped, the rounds run out (20) or 6 rounds bring no
progress. Vertices far from a fold are never moved, so correspondence elsewhere is unchanged.

What smoothing cannot open are pleats of a few triangles where a vertex slid past a fixed base
point (under the nostrils, beside ``nose_base_1``/``nose_base_3``) or a seam vertex is held.
Two final stages deal with them. The kernel stage (:func:`_kernel_repair`) moves each vertex of a
flipped triangle to the Chebyshev centre of its fan's kernel (the positions that turn every fan
triangle the right way: a convex polygon, since that test is linear in the vertex) and back onto
the scan where the fan stays right. The release stage (:func:`_release_folds`) solves what is
still folded as a membrane held by its unfolded neighbours, off the scan (flag OUTSIDE) except
where projecting back turns nothing over; a patch that does not improve is put back.

Measured on the 21 synthetic scans of bench/mesh_quality.py (with the hole-aware placement of
derived base points in :mod:`~facereg.registration.subdivide`): fold-overs per scan mean 15.8 ->
1.2, max 170 -> 5, scans over 5: 11 -> 0, coverage 0.9222 -> 0.9227.

A triangle counts as flipped when its normal points against its base triangle's (the registration's
``fold_mask``) or against the area-weighted normal of its own neighbourhood (a local flip, which also
catches folds inside strongly curved base triangles).

Quality report (:func:`mesh_quality`): fold-overs, local flips, the smallest triangle angle and the
share of triangles below 10 degrees, normal jumps (edges whose two triangles differ by more than
60 degrees) and degenerate triangles.
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from facereg import geometry

#: Dihedral angle (degrees) above which the normals of two neighbouring triangles count as a jump.
NORMAL_JUMP_DEG = 60.0
#: Triangle angle (degrees) below which a triangle counts as a sliver in the report.
SLIVER_ANGLE_DEG = 10.0


#: A base triangle whose normal is farther than this (degrees) from its neighbours' stands
#: (a wall seen edge-on, or turned over): its fine triangles are checked against the neighbours'.
STANDING_DEG = 60.0


def fold_reference_normals(base_vertices: NDArray, base_faces: NDArray, *,
                           candidates: NDArray | None = None) -> NDArray[np.float64]:
    """(t, 3) the normal each base triangle's fine triangles are checked against for fold-overs.

    A base triangle's own normal (length 2 x area), except for a standing one: a thin triangle
    between points that line up seen from the front (the mouth corner's ``lip_outer_00``,
    ``lip_inner_0``, ``lip_outer_01``) stands on edge or turns over on many faces, while the scan
    surface its fine triangles lie on faces the front like its neighbours. When its unit normal is
    more than :data:`STANDING_DEG` from the area-weighted normal of the base triangles sharing a
    corner with it, that neighbourhood normal (scaled to the triangle's length) is its reference.

    Parameters
    ----------
    base_vertices : (b, 3) float
        Base point positions (mm).
    base_faces : (t, 3) int
    candidates : (t,) bool, optional
        The base triangles that may stand (the registration passes its ``lips`` triangles: the
        steep sides of the nose are real walls whose own normal is the right reference); default none.
    """
    normals = geometry.face_normals_unnormalized(base_vertices, base_faces)
    t = len(base_faces)
    if candidates is None or t < 2 or not np.any(candidates):
        return normals
    neighbourhood = _corner_sharing(base_faces) @ normals
    length = np.linalg.norm(normals, axis=1)
    around = np.linalg.norm(neighbourhood, axis=1)
    cosine = np.einsum("ij,ij->i", normals, neighbourhood) / np.maximum(length * around, 1e-300)
    standing = np.asarray(candidates, bool) & (around > 0) & (cosine < np.cos(np.radians(STANDING_DEG)))
    reference = normals.copy()
    reference[standing] = neighbourhood[standing] * (np.maximum(length[standing], 1e-12) / around[standing])[:, None]
    return reference


def _corner_sharing(base_faces: NDArray) -> scipy.sparse.csr_matrix:
    """(t, t) 1 where two base triangles share a corner (not on the diagonal); made once per
    triangulation (the repair asks for the fold references after every round that moves a base
    point)."""
    faces = np.ascontiguousarray(base_faces)
    return _corner_sharing_of(faces.tobytes(), faces.dtype.str, faces.shape)


@lru_cache(maxsize=8)
def _corner_sharing_of(data: bytes, dtype: str, shape: tuple[int, ...]) -> scipy.sparse.csr_matrix:
    base_faces = np.frombuffer(data, dtype=dtype).reshape(shape)
    t = len(base_faces)
    incidence = scipy.sparse.csr_matrix((np.ones(3 * t), (np.repeat(np.arange(t), 3), np.ravel(base_faces))),
                                        shape=(t, int(np.max(base_faces)) + 1))
    shared = (incidence @ incidence.T).tolil()
    shared.setdiag(0)                                     # the triangles sharing a corner, not itself
    shared = shared.tocsr()
    shared.eliminate_zeros()
    shared.data[:] = 1.0
    return shared


def base_fold_mask(vertices: NDArray, faces: NDArray, face_parent: NDArray, base_faces: NDArray,
                   base_count: int, *, candidates: NDArray | None = None) -> NDArray[np.bool_]:
    """(m,) fine triangles whose normal points against their base triangle's fold reference
    (:func:`fold_reference_normals`: its normal, or its neighbours' where it stands).

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm); the first `base_count` are the base points.
    faces, face_parent : (m, 3) int, (m,) int
        Fine triangles and the base triangle each lies in.
    base_faces : (t, 3) int
        Base triangles over the first `base_count` vertices.
    candidates : (t,) bool, optional
        Base triangles that may stand (:func:`fold_reference_normals`); a registration's
        ``fold_mask`` uses its base's ``lips`` triangles.
    """
    fine = geometry.face_normals_unnormalized(vertices, faces)
    parent = fold_reference_normals(vertices[:base_count], base_faces, candidates=candidates)[face_parent]
    return np.einsum("ij,ij->i", fine, parent) < 0


def local_flip_mask(vertices: NDArray, faces: NDArray) -> NDArray[np.bool_]:
    """(m,) triangles whose normal points against the area-weighted normal of their corners' fans."""
    fine = geometry.face_normals_unnormalized(vertices, faces)   # length = 2 x area
    incidence = geometry.vertex_face_incidence(faces, len(vertices))
    vertex_sum = incidence @ fine
    neighbourhood = geometry.corner_sum(vertex_sum, faces) - 2.0 * fine   # the fans without the face itself
    return np.einsum("ij,ij->i", fine, neighbourhood) < 0


def triangle_angles(vertices: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """(m, 3) interior angles in degrees (0 for a degenerate corner)."""
    p = vertices[faces]
    angles = np.zeros(faces.shape, dtype=np.float64)
    for k in range(3):
        u = p[:, (k + 1) % 3] - p[:, k]
        v = p[:, (k + 2) % 3] - p[:, k]
        denominator = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
        cosine = np.einsum("ij,ij->i", u, v) / np.where(denominator > 0, denominator, 1.0)
        angles[:, k] = np.where(denominator > 0, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))), 0.0)
    return angles


def normal_jump_count(vertices: NDArray, faces: NDArray, *, threshold_deg: float = NORMAL_JUMP_DEG) -> int:
    """Interior edges whose two triangles' normals differ by more than `threshold_deg`."""
    table = geometry.edge_table(faces)
    normals = geometry.face_normals(vertices, faces)
    edge_of = table.face_edge.ravel()
    face_of = np.repeat(np.arange(len(faces)), 3)
    interior = table.face_count[edge_of] == 2
    order = np.argsort(edge_of[interior], kind="stable")
    pairs = face_of[interior][order].reshape(-1, 2)
    cosine = np.einsum("ij,ij->i", normals[pairs[:, 0]], normals[pairs[:, 1]])
    return int((cosine < np.cos(np.radians(threshold_deg))).sum())


def mesh_quality(vertices: NDArray, faces: NDArray, *, fold_mask: NDArray | None = None,
                 mask: NDArray | None = None) -> dict:
    """Quality figures of one registered mesh.

    Parameters
    ----------
    vertices : (n, 3) float
        Positions (mm).
    faces : (m, 3) int
    fold_mask : (m,) bool, optional
        Fold-overs against the base triangles (``Registration.fold_mask``), counted as ``fold_overs``.
    mask : (m,) bool, optional
        Triangles to include (default all).

    Returns
    -------
    dict with ``fold_overs`` (None without `fold_mask`), ``local_flips``, ``min_angle_deg``,
    ``sliver_share`` (triangles with an angle below :data:`SLIVER_ANGLE_DEG`), ``normal_jumps``
    (edges above :data:`NORMAL_JUMP_DEG`), ``degenerate`` (zero-area triangles), ``triangles``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if mask is not None:
        faces = faces[np.asarray(mask, dtype=bool)]
        fold_mask = None if fold_mask is None else np.asarray(fold_mask, dtype=bool)[np.asarray(mask, dtype=bool)]
    angles = triangle_angles(vertices, faces)
    smallest = angles.min(axis=1) if len(faces) else np.zeros(0)
    degenerate = geometry.degenerate_face_mask(vertices, faces)
    return {"fold_overs": None if fold_mask is None else int(np.count_nonzero(fold_mask)),
            "local_flips": int(local_flip_mask(vertices, faces).sum()),
            "min_angle_deg": round(float(smallest[~degenerate].min()) if (~degenerate).any() else 0.0, 3),
            "sliver_share": round(float((smallest < SLIVER_ANGLE_DEG).mean()) if len(faces) else 0.0, 5),
            "normal_jumps": normal_jump_count(vertices, faces),
            "degenerate": int(degenerate.sum()), "triangles": int(len(faces))}


def _adjacency(faces: NDArray, n: int) -> scipy.sparse.csr_matrix:
    adjacency = geometry.vertex_adjacency(faces, n).tocsr()
    adjacency.data[:] = 1.0
    return adjacency


def _row_entries(indptr: NDArray, rows: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Positions in a CSR matrix's ``indices``/``data`` of the entries of `rows`, row by row in
    stored order, and each row's entry count (the rows of a few hundred vertices, without slicing
    the sparse matrix)."""
    rows = np.asarray(rows, dtype=np.int64)
    start = indptr[rows]
    count = indptr[rows + 1] - start
    return np.repeat(start - (np.cumsum(count) - count), count) + np.arange(int(count.sum())), count


def untangle(scan, vertices: NDArray, face: NDArray, bary: NDArray, status: NDArray, topology,
             base_faces: NDArray, *, rounds: int = 20, smoothing_steps: int = 4, step: float = 0.5,
             max_offset: float = 0.5, fixed: NDArray | None = None,
             tied: NDArray | None = None, patience: int = 6, release: bool = True,
             kernel_fixed: NDArray | None = None, standing: NDArray | None = None
             ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Repair fold-overs by local relaxation kept on the scan (see the module notes).

    Parameters
    ----------
    scan : facereg.registration.subdivide._ScanIndex
        The scan being registered.
    vertices, face, bary, status : (n, 3) float, (n,) int, (n, 3) float, (n,) uint8
        The registration's vertices (mm), scan triangle + barycentric per vertex and flags.
    topology : Topology
        The fine topology (``faces``, ``face_parent``, ``base_count``).
    base_faces : (t, 3) int
        The base triangles.
    rounds : int
        Largest number of smooth-and-reproject rounds.
    smoothing_steps : int
        Umbrella steps per round.
    step : float
        Fraction of the umbrella vector moved per step.
    max_offset : float
        Reprojection bound as a fraction of the vertex's mean edge length.
    fixed : (n,) bool, optional
        Vertices that must not move (besides the base points).
    tied : (k, 2) int, optional
        Vertex pairs that move together and stay at one point (a closed lip seam).
    patience : int
        Stop after this many rounds without fewer flipped triangles.
    release : bool
        Let the vertices of folds still there after the rounds leave the scan and open as a
        membrane (:func:`_release_folds`; flagged OUTSIDE).
    kernel_fixed : (n,) bool, optional
        Vertices the kernel stage (:func:`_kernel_repair`) must not move either; default `fixed`.
        A vertex held during smoothing (a partly pulled lip-seam vertex) may still need a small
        move into its fan's kernel to turn its triangles the right way.
    standing : (t,) bool, optional
        Base triangles that may stand (`candidates` of :func:`fold_reference_normals`).

    Returns
    -------
    vertices, face, bary, status : new arrays (the inputs are not modified).
    """
    from facereg.registration.subdivide import OUTSIDE, _project

    faces = np.asarray(topology.faces)
    n = len(vertices)
    b = int(topology.base_count)
    vertices, face, bary, status = vertices.copy(), face.copy(), bary.copy(), status.copy()

    # Flip masks and normals are kept up to date incrementally: a round moves a few hundred vertices,
    # so only the triangles around them are recomputed (the same arithmetic as the whole-mesh
    # masks, row for row, so the result does not depend on it).
    incidence = geometry.vertex_face_incidence(faces, n)
    incident_start, incident_face, incident_weight = incidence.indptr, incidence.indices, incidence.data
    fine = geometry.face_normals_unnormalized(vertices, faces)   # length = 2 x area
    vertex_sum = incidence @ fine
    base_normals = fold_reference_normals(vertices[:b], base_faces, candidates=standing)
    parent = base_normals[topology.face_parent]

    def flips(face_ids):
        own = fine[face_ids]
        neighbourhood = geometry.corner_sum(vertex_sum, faces[face_ids]) - 2.0 * own
        return ((np.einsum("ij,ij->i", own, parent[face_ids]) < 0)
                | (np.einsum("ij,ij->i", own, neighbourhood) < 0))

    def incident(vertex_ids):
        return _row_entries(incident_start, vertex_ids)

    def faces_around(vertex_ids):
        mask = np.zeros(len(faces), dtype=bool)
        mask[incident_face[incident(vertex_ids)[0]]] = True
        return np.flatnonzero(mask)

    def refresh_vertex_sum(vertex_ids):
        # incidence[vertex_ids] @ fine without slicing the sparse matrix: bincount adds each row's
        # terms in CSR order from 0, as the sparse product does, so the sums are the same bits.
        at, count = incident(vertex_ids)
        row = np.repeat(np.arange(len(vertex_ids)), count)
        terms = incident_weight[at, None] * fine[incident_face[at]]
        for axis in range(3):
            vertex_sum[vertex_ids, axis] = np.bincount(row, weights=terms[:, axis], minlength=len(vertex_ids))

    def moved(vertex_ids):
        """Refresh the normals of the triangles around moved vertices and the flip marks they affect."""
        nonlocal parent, base_normals
        if len(vertex_ids) == 0:
            return
        if np.min(vertex_ids) < b:
            now = fold_reference_normals(vertices[:b], base_faces, candidates=standing)
            if not np.array_equal(now, base_normals):      # base points moved (a tied pair holds one)
                base_normals = now
                parent = base_normals[topology.face_parent]
        touched = faces_around(vertex_ids)
        fine[touched] = geometry.face_normals_unnormalized(vertices, faces[touched])
        corners = np.zeros(n, dtype=bool)
        corners[faces[touched]] = True
        corners = np.flatnonzero(corners)
        refresh_vertex_sum(corners)
        affected = faces_around(corners)
        flipped[affected] = flips(affected)

    flipped = flips(np.arange(len(faces)))
    if not flipped.any():
        return vertices, face, bary, status
    adjacency = _adjacency(faces, n)
    ring_start, ring_vertex = adjacency.indptr, adjacency.indices
    border_edges = geometry.boundary_edges(faces)
    border = np.zeros(n, dtype=bool)
    border[border_edges.ravel()] = True
    # Border vertices slide along the border only (their neighbours on it), so the rim keeps its
    # shape while crossed border vertices (an inner lip contour landing on the wrong lip) untangle.
    along = scipy.sparse.coo_matrix((np.ones(2 * len(border_edges)),
                                     (border_edges.ravel(), border_edges[:, ::-1].ravel())), shape=(n, n)).tocsr()
    neighbours = scipy.sparse.diags((~border).astype(np.float64)) @ adjacency + along
    degree = np.asarray(neighbours.sum(axis=1)).ravel()
    umbrella = (scipy.sparse.diags(1.0 / np.maximum(degree, 1.0)) @ neighbours).tocsr()
    # Late rounds: a border vertex that landed on the wrong side (an upper-lip vertex on the lower lip)
    # cannot untangle along the border alone; it may then also move toward the surface it bounds.
    degree_all = np.asarray(adjacency.sum(axis=1)).ravel()
    umbrella_all = (scipy.sparse.diags(1.0 / np.maximum(degree_all, 1.0)) @ adjacency).tocsr()
    movable = np.ones(n, dtype=bool)
    movable[:b] = False
    if fixed is not None:
        movable &= ~np.asarray(fixed, dtype=bool)
    edges = geometry.unique_edges(faces)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    mean_edge = (np.bincount(edges.ravel(), weights=np.repeat(length, 2), minlength=n)
                 / np.maximum(np.bincount(edges.ravel(), minlength=n), 1))
    best_count, best = int(flipped.sum()), (vertices.copy(), face.copy(), bary.copy(), status.copy())
    best_round = 0
    for round_index in range(rounds):
        if not flipped.any():
            break
        region = np.zeros(n, dtype=bool)
        region[faces[flipped].ravel()] = True
        for _ in range(1 + round_index // 4):   # grow the neighbourhood as rounds go by
            # by one ring: the neighbours of the region's vertices (the adjacency is symmetric), read
            # from its CSR rows rather than by a product over the whole mesh
            region[ring_vertex[_row_entries(ring_start, np.flatnonzero(region))[0]]] = True
        free = region & movable
        if not free.any():
            break
        index = np.flatnonzero(free)
        operator = umbrella if round_index < rounds // 2 else umbrella_all
        # operator[index] @ vertices without slicing the sparse matrix: bincount adds each row's
        # terms in CSR order from 0, as the sparse product does (the same bits).
        at, count = _row_entries(operator.indptr, index)
        row, column, weight = np.repeat(np.arange(len(index)), count), operator.indices[at], operator.data[at, None]
        target = np.empty((len(index), 3))
        for _ in range(smoothing_steps):
            terms = weight * vertices[column]
            for axis in range(3):
                target[:, axis] = np.bincount(row, weights=terms[:, axis], minlength=len(index))
            vertices[index] += step * (target - vertices[index])
            if tied is not None:
                vertices[tied] = vertices[tied].mean(axis=1, keepdims=True)
        changed = index if tied is None or not len(tied) else np.union1d(index, tied.ravel())
        moved(changed)
        on_scan = index[status[index] != OUTSIDE]
        if len(on_scan):
            normals = geometry.normalize_rows(vertex_sum[on_scan])
            projection = _project(scan, vertices[on_scan], normals, max_offset * mean_edge[on_scan] + 1e-6)
            vertices[on_scan] = projection.points
            face[on_scan], bary[on_scan] = projection.face, projection.barycentric
            status[on_scan] = (status[on_scan] & ~np.uint8(7)) | projection.status
        if tied is not None and len(tied):
            pair = tied[free[tied].any(axis=1)]
            if len(pair):
                closest = scan.mesh.closest_points(vertices[pair].mean(axis=1))
                for k in range(2):
                    vertices[pair[:, k]] = closest.points
                    face[pair[:, k]], bary[pair[:, k]] = closest.face_index, closest.barycentric
        moved(changed if tied is None or not len(tied) else np.union1d(changed, pair.ravel()))
        count = int(flipped.sum())
        if count < best_count:
            best_count, best = count, (vertices.copy(), face.copy(), bary.copy(), status.copy())
            best_round = round_index
        elif round_index - best_round >= patience:   # stuck (folds held by base points)
            break
    # Base points never move, so the base normals are fixed from here on.
    parent = fold_reference_normals(best[0][:b], base_faces, candidates=standing)[topology.face_parent]
    if best_count:
        kernel_movable = movable if kernel_fixed is None else (np.arange(n) >= b) & ~np.asarray(kernel_fixed, bool)
        best = _kernel_repair(scan, *best, faces, incidence, parent=parent, movable=kernel_movable, tied=tied,
                              max_offset=max_offset)
    if release and _flip_mask(best[0], faces, parent, incidence).any():
        best = _release_folds(scan, *best, faces, incidence, parent=parent, movable=movable, adjacency=adjacency,
                              tied=tied, outside_flag=OUTSIDE, max_offset=max_offset)
    return best


def untangle_free(vertices: NDArray, faces: NDArray, reference: NDArray, *, fixed: NDArray | None = None,
                  sweeps: int = 10, grow: int = 3) -> NDArray[np.float64]:
    """Untangle a mesh that has no scan to stay on (a caricature, a morph target at full weight).

    The final stages of :func:`untangle` without the scan: every vertex of a triangle that points
    against its `reference` normal (or against its neighbourhood's) moves to the Chebyshev centre
    of its fan's kernel (:func:`_kernel_repair`), and what is still folded opens as a membrane held by
    its unfolded neighbours (:func:`_release_folds`, patches that do not improve kept as they were).
    Vertices away from folds do not move.

    Parameters
    ----------
    vertices : (n, 3) float
        Positions (mm).
    faces : (m, 3) int
    reference : (m, 3) float
        Direction each triangle should face (e.g. the same triangle's normal on the undeformed face).
    fixed : (n,) bool, optional
        Vertices that must not move (besides the mesh border, which never moves).

    Returns
    -------
    (n, 3) float64, a new array.
    """
    vertices = np.array(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    movable = np.ones(n, dtype=bool) if fixed is None else ~np.asarray(fixed, dtype=bool)
    movable[geometry.boundary_edges(faces).ravel()] = False   # the rim and openings keep their outline
    incidence = geometry.vertex_face_incidence(faces, n)
    parent = np.asarray(reference, dtype=np.float64)
    if not _flip_mask(vertices, faces, parent, incidence).any():
        return vertices
    dummy = (np.zeros(n, dtype=np.int64), np.zeros((n, 3)), np.zeros(n, dtype=np.uint8))
    vertices = _kernel_repair(None, vertices, *dummy, faces, incidence, parent=parent, movable=movable, tied=None,
                              max_offset=0.5, sweeps=sweeps)[0]
    if _flip_mask(vertices, faces, parent, incidence).any():
        vertices = _release_folds(None, vertices, *dummy, faces, incidence, parent=parent, movable=movable,
                                  adjacency=_adjacency(faces, n), tied=None, outside_flag=np.uint8(4),
                                  max_offset=0.5, grow=grow)[0]
    return vertices


def _flip_mask(vertices: NDArray, faces: NDArray, parent: NDArray, incidence) -> NDArray[np.bool_]:
    """Flipped against the base triangle (`parent` normals) or locally (as :func:`untangle`).

    `incidence` is ``geometry.vertex_face_incidence(faces, n)`` (built once by the caller).
    """
    fine = geometry.face_normals_unnormalized(vertices, faces)
    neighbourhood = geometry.corner_sum(incidence @ fine, faces) - 2.0 * fine
    return (np.einsum("ij,ij->i", fine, parent) < 0) | (np.einsum("ij,ij->i", fine, neighbourhood) < 0)


def _cross(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Row-wise cross product of (k, 3) arrays (np.cross's axis handling dominates for small k)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


@lru_cache(maxsize=64)
def _triples(count: int) -> NDArray[np.int64]:
    return np.array(list(itertools.combinations(range(count), 3)), dtype=np.int64)


def _chebyshev_centre(matrix: NDArray, rhs: NDArray, box: float, cap: float) -> NDArray | None:
    """Maximise s subject to ``matrix @ (alpha, beta, s) <= rhs``, |alpha|, |beta| <= box, s <= cap.

    The optimum of a 3-variable linear programme is at a vertex of its feasible set, so every
    triple of constraints (a fan has 4-8 triangles: at most a few hundred triples) is solved at once
    and the best feasible one kept; ``(alpha, beta, s)``, or None if nothing is feasible. Much
    cheaper than a general LP solver for these sizes.
    """
    bounds = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    a = np.vstack([matrix, bounds])
    b = np.concatenate([rhs, [box, box, box, box, cap]])
    triples = _triples(len(a))
    systems = a[triples]
    determinant = np.linalg.det(systems)
    regular = np.abs(determinant) > 1e-12 * (np.abs(systems).max(axis=(1, 2)) ** 3 + 1e-300)
    if not regular.any():
        return None
    points = np.linalg.solve(systems[regular], b[triples[regular]][..., None])[..., 0]
    slack = 1e-9 * (np.abs(b).max() + 1.0)
    feasible = np.all(points @ a.T <= b + slack, axis=1)
    if not feasible.any():
        return None
    candidates = points[feasible]
    return candidates[np.argmax(candidates[:, 2])]


def _fan_margin(point: NDArray, a: NDArray, c: NDArray, normal: NDArray) -> NDArray[np.float64]:
    """(k,) ``normal . ((a - point) x (c - point))``: > 0 where fan triangle (point, a, c) faces `normal`."""
    return np.einsum("ij,ij->i", normal, _cross(a - point, c - point))


def _fan_kernel_centre(vertices: NDArray, faces: NDArray, group: NDArray, fan: NDArray, unit_parent: NDArray, *,
                       force: bool = False):
    """Chebyshev centre of the kernel of the fan `fan` around the vertex `group` (one point, see
    :func:`_kernel_repair`), or None when the fan is right already (unless `force`) or has no kernel.

    Returns ``(centre, tangent normal, mean opposite-edge length, (a, c, normal))``.
    """
    corners = faces[fan]
    position = np.argmax(np.isin(corners, group), axis=1)
    a = vertices[corners[np.arange(len(fan)), (position + 1) % 3]]
    c = vertices[corners[np.arange(len(fan)), (position + 2) % 3]]
    normal = unit_parent[fan]
    x0 = vertices[group[0]]
    if not force and (_fan_margin(x0, a, c, normal) > 0).all():
        return None
    edge = c - a
    length = np.linalg.norm(edge, axis=1)
    scale = float(length.mean()) + 1e-12
    tangent_normal = geometry.normalize_rows(normal.sum(axis=0)[None])[0]
    helper = np.eye(3)[int(np.argmin(np.abs(tangent_normal)))]
    u = geometry.normalize_rows(_cross(tangent_normal, helper)[None])[0]
    w = _cross(tangent_normal, u)
    # g(v) = v . (n x e) + n . (a x c) >= s |e|, with v = x0 + alpha u + beta w
    gradient = _cross(normal, edge)
    value = gradient @ x0 + np.einsum("ij,ij->i", normal, _cross(a, c))
    matrix = np.stack([-(gradient @ u), -(gradient @ w), length], axis=1)
    solution = _chebyshev_centre(matrix, value, 2.0 * scale, scale)
    if solution is None or solution[2] <= 1e-3 * scale:   # no kernel (or a sliver's)
        return None
    return x0 + solution[0] * u + solution[1] * w, tangent_normal, scale, (a, c, normal)


def _kernel_repair(scan, vertices, face, bary, status, faces, incidence, *, parent, movable, tied,
                   max_offset: float, sweeps: int = 10):
    """Move each vertex of a flipped triangle into the kernel of its fan, then back onto the scan if that keeps it.

    A pleat next to a base point (a vertex that slid past the landmark beside a nostril) survives
    smoothing: the umbrella centroid of its neighbours is not inside their star when the fixed
    landmark is one of them. Whether a fan triangle ``(v, a, c)`` points along its base triangle's
    normal ``n`` is linear in ``v``: ``v . (n x (c - a)) + n . (a x c) > 0``, so the positions
    that turn all of a vertex's triangles the right way are a convex polygon (the fan's kernel).
    Each vertex of a flipped triangle (base points and `movable` False excepted; a tied seam pair
    moves as one point into the kernel of both its fans) goes to the Chebyshev centre of that
    polygon within its tangent plane (a 3-variable linear programme, :func:`_chebyshev_centre`),
    Gauss-Seidel over the vertices, a few sweeps. It then goes back onto the scan by the ray rule
    along its normal if the fan stays right there; else it stays at the centre, flagged OUTSIDE
    (with its closest scan triangle). A vertex whose fan has no kernel stays put. Without a scan
    (`scan` None, :func:`untangle_free`) the vertex stays at the centre.
    """
    from facereg.registration.subdivide import OUTSIDE, _project

    vertices, face, bary, status = vertices.copy(), face.copy(), bary.copy(), status.copy()
    locked = ~np.asarray(movable, dtype=bool)
    # A closed seam pair is one point with two fans: it moves as one, into both fans' kernel.
    partner = np.arange(len(vertices))
    if tied is not None and len(tied):
        tied = np.asarray(tied)
        partner[tied[:, 0]], partner[tied[:, 1]] = tied[:, 1], tied[:, 0]
        locked[tied[locked[tied].any(axis=1)].ravel()] = True
    vertex_faces = incidence.tocsr()
    unit_parent = geometry.normalize_rows(parent)

    def fan_of(vertex):
        if partner[vertex] == vertex:
            return np.array([vertex]), vertex_faces.indices[vertex_faces.indptr[vertex]:vertex_faces.indptr[vertex + 1]]
        group = np.unique([vertex, partner[vertex]])
        fan = np.unique(np.concatenate([vertex_faces.indices[vertex_faces.indptr[v]:vertex_faces.indptr[v + 1]]
                                        for v in group]))
        return group, fan[np.isin(faces[fan], group).sum(axis=1) == 1]

    for _ in range(sweeps):
        flipped = _flip_mask(vertices, faces, parent, incidence)
        candidates = np.unique(faces[flipped].ravel())
        candidates = candidates[~locked[candidates]]
        if not len(candidates):
            break
        changed = False
        for vertex in candidates.tolist():
            group, fan = fan_of(vertex)
            found = _fan_kernel_centre(vertices, faces, group, fan, unit_parent)
            if found is None:
                continue
            centre, tangent_normal, scale, (a, c, normal) = found
            changed = True
            if scan is None:
                vertices[group] = centre
                continue
            projection = _project(scan, centre[None], tangent_normal[None],
                                  np.array([max_offset * scale + 1e-6]))
            if projection.status[0] != OUTSIDE and (_fan_margin(projection.points[0], a, c, normal) > 0).all():
                vertices[group] = projection.points[0]
                face[group], bary[group] = projection.face[0], projection.barycentric[0]
                status[group] = (status[group] & ~np.uint8(7)) | projection.status[0]
            else:
                closest = scan.mesh.closest_points(centre[None])
                vertices[group] = centre
                face[group], bary[group] = closest.face_index[0], closest.barycentric[0]
                status[group] = (status[group] & ~np.uint8(7)) | OUTSIDE
            changed = True
        if not changed:
            break
    return vertices, face, bary, status


def _release_folds(scan, vertices, face, bary, status, faces, incidence, *, parent, movable, adjacency, tied,
                   outside_flag, max_offset: float, grow: int = 3, steps: int = 30):
    """Let the vertices of folds the on-scan repair could not open leave the scan (flag OUTSIDE).

    What remains after :func:`untangle`'s rounds are pleats of a few triangles in a crease of the
    scan (under the nostrils, along the inner lip contour, at a hole's rim): every point of the scan
    the rays or the closest point offer there keeps the pleat, because the scan surface itself folds
    back under the vertex. The vertices of the still-flipped triangles (base points and `movable`
    False excepted) are then solved as a membrane held by their unflipped neighbours (harmonic:
    repeated umbrella averaging with the rest fixed), which opens a pleat whose rim is not folded;
    if triangles are still flipped the free patch grows by a ring (up to `grow` rings). A released
    vertex that ends within 0.01 mm of the scan stays on it (snapped to its closest point); the
    others are flagged `outside_flag`, with their closest scan triangle as for any OUTSIDE vertex.
    The release is kept only if it leaves fewer flipped triangles.
    """
    from facereg.registration.subdivide import _project

    vertices, face, bary, status = vertices.copy(), face.copy(), bary.copy(), status.copy()
    flipped = _flip_mask(vertices, faces, parent, incidence)
    initial = flipped.copy()
    before = int(flipped.sum())
    start = vertices.copy()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    umbrella = (scipy.sparse.diags(1.0 / np.maximum(degree, 1.0)) @ adjacency).tocsr()
    released = np.zeros(len(vertices), dtype=bool)
    seed = np.zeros(len(vertices), dtype=bool)
    for ring in range(grow + 1):
        if not flipped.any():
            break
        seed[faces[flipped].ravel()] = True
        region = geometry.grow_rings(seed, adjacency, ring)
        index = np.flatnonzero(region & movable)
        if not len(index):
            break
        released[index] = True
        operator = umbrella[index]
        for _ in range(steps):
            vertices[index] = operator @ vertices
            if tied is not None and len(tied):
                vertices[tied] = vertices[tied].mean(axis=1, keepdims=True)
        flipped = _flip_mask(vertices, faces, parent, incidence)
    if flipped.any():
        # Patches still folded (a pleat around a base point, which cannot move) go back as they were.
        # Components numbered as scipy.sparse.csgraph.connected_components numbers them, without its
        # import (0.15-0.2 s: it pulls in scipy.linalg).
        index = np.flatnonzero(released)
        label, count, vertex_label = geometry.vertex_set_patches(adjacency, index, len(vertices))
        face_label = geometry.corner_max(vertex_label, faces)   # patches are separated by unreleased rings
        touched = face_label >= 0
        was = np.bincount(face_label[touched & initial], minlength=count)
        now = np.bincount(face_label[touched & flipped], minlength=count)
        revert = index[(now >= was)[label]]
        if tied is not None and len(tied):   # the two lips of a closed seam are separate patches
            back = np.zeros(len(vertices), dtype=bool)
            back[revert] = True
            back[tied[back[tied].any(axis=1)].ravel()] = True
            revert = np.flatnonzero(back)
        vertices[revert] = start[revert]
        released[revert] = False
        flipped = _flip_mask(vertices, faces, parent, incidence)
    if int(flipped.sum()) >= before:
        return start, face, bary, status
    if scan is None:
        return vertices, face, bary, status
    index = np.flatnonzero(released & np.any(vertices != start, axis=1))
    closest = scan.mesh.closest_points(vertices[index])
    face[index], bary[index] = closest.face_index, closest.barycentric
    status[index] = (status[index] & ~np.uint8(7)) | outside_flag
    # Back onto the scan (the registration's ray rule along the membrane's normals) wherever that
    # turns no triangle over: most of a membrane lies within a fraction of a millimetre of the scan.
    membrane = vertices.copy()
    normals = geometry.vertex_normals(vertices, faces)[index]
    edges = geometry.unique_edges(faces)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    mean_edge = (np.bincount(edges.ravel(), weights=np.repeat(length, 2), minlength=len(vertices))
                 / np.maximum(np.bincount(edges.ravel(), minlength=len(vertices)), 1))
    projection = _project(scan, vertices[index], normals, max_offset * mean_edge[index] + 1e-6)
    back = index[projection.status != outside_flag]
    keep = projection.status != outside_flag
    vertices[back] = projection.points[keep]
    attempt = (face.copy(), bary.copy(), status.copy())
    attempt[0][back], attempt[1][back] = projection.face[keep], projection.barycentric[keep]
    attempt[2][back] = (status[back] & ~np.uint8(7)) | projection.status[keep]
    if tied is not None and len(tied):
        loose = np.any(vertices[tied[:, 0]] != vertices[tied[:, 1]], axis=1)
        vertices[tied[loose]] = membrane[tied[loose]]
        back = np.setdiff1d(back, tied[loose].ravel())
    trying = np.zeros(len(vertices), dtype=bool)
    trying[back] = True
    for _ in range(6):   # undo the projection around triangles it turned over
        now = _flip_mask(vertices, faces, parent, incidence)
        undo = np.zeros(len(vertices), dtype=bool)
        undo[faces[now & ~flipped].ravel()] = True
        if tied is not None and len(tied):   # a closed seam pair goes back as one point
            undo[tied[undo[tied].any(axis=1)].ravel()] = True
        undo &= trying
        if not undo.any():
            break
        vertices[undo] = membrane[undo]
        trying &= ~undo
    chosen = np.flatnonzero(trying)
    face[chosen], bary[chosen], status[chosen] = attempt[0][chosen], attempt[1][chosen], attempt[2][chosen]
    return vertices, face, bary, status
