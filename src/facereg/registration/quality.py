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
every few rounds, until no triangle is flipped or the rounds run out. Vertices far from a fold
are never moved, so correspondence elsewhere is unchanged.

A triangle counts as flipped when its normal points against its base triangle's (the registration's
``fold_mask``) or against the area-weighted normal of its own neighbourhood (a local flip, which also
catches folds inside strongly curved base triangles).

Quality report (:func:`mesh_quality`): fold-overs, local flips, the smallest triangle angle and the
share of triangles below 10 degrees, normal jumps (edges whose two triangles differ by more than
60 degrees) and degenerate triangles.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from facereg import geometry

#: Dihedral angle (degrees) above which the normals of two neighbouring triangles count as a jump.
NORMAL_JUMP_DEG = 60.0
#: Triangle angle (degrees) below which a triangle counts as a sliver in the report.
SLIVER_ANGLE_DEG = 10.0


def base_fold_mask(vertices: NDArray, faces: NDArray, face_parent: NDArray, base_faces: NDArray,
                   base_count: int) -> NDArray[np.bool_]:
    """(m,) fine triangles whose normal points against their base triangle's normal.

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm); the first `base_count` are the base points.
    faces, face_parent : (m, 3) int, (m,) int
        Fine triangles and the base triangle each lies in.
    base_faces : (t, 3) int
        Base triangles over the first `base_count` vertices.
    """
    fine = geometry.face_normals_unnormalized(vertices, faces)
    parent = geometry.face_normals_unnormalized(vertices[:base_count], base_faces)[face_parent]
    return np.einsum("ij,ij->i", fine, parent) < 0


def local_flip_mask(vertices: NDArray, faces: NDArray) -> NDArray[np.bool_]:
    """(m,) triangles whose normal points against the area-weighted normal of their corners' fans."""
    fine = geometry.face_normals_unnormalized(vertices, faces)   # length = 2 x area
    incidence = geometry.vertex_face_incidence(faces, len(vertices))
    vertex_sum = incidence @ fine
    neighbourhood = vertex_sum[faces].sum(axis=1) - 2.0 * fine   # the fans without the face itself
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
             base_faces: NDArray, *, rounds: int = 40, smoothing_steps: int = 4, step: float = 0.5,
             max_offset: float = 0.5, fixed: NDArray | None = None,
             tied: NDArray | None = None, patience: int = 40) -> tuple[NDArray, NDArray, NDArray, NDArray]:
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
    base_normals = geometry.face_normals_unnormalized(vertices[:b], base_faces)
    parent = base_normals[topology.face_parent]

    def flips(face_ids):
        own = fine[face_ids]
        neighbourhood = vertex_sum[faces[face_ids]].sum(axis=1) - 2.0 * own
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
            now = geometry.face_normals_unnormalized(vertices[:b], base_faces)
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
    return best
