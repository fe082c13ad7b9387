"""Array-only geometry kernels: normals, areas, edges, boundaries, components, similarity fits.

Every function takes plain numpy arrays (vertices (n, 3) float in mm, faces (m, 3) int) and
returns new arrays; nothing is modified in place.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg._validate import as_points

# scipy.sparse (0.15 s) and scipy.sparse.csgraph (0.2 s) are imported inside the functions that
# need them, so commands that only read a mesh and cast rays never pay for them.

# Threads of a kd-tree query: scipy's cKDTree answers each query point on its own and releases the
# GIL while doing so, so a query split over threads returns the same arrays, bit for bit. Below
# `_PARALLEL_QUERIES` points (~1-2 ms on one core) the threads' start costs about what they save.
# A thread helps only on a core nobody else wants: measured on this 2-core machine at load ~4
# (`facereg landmark`, 90k / 240k-vertex scans, medians of 5 alternated runs), two threads per
# query took 3.81 / 7.95 s against 3.00 / 6.40 s with one. So threads are used only while the
# machine has a spare core: the 1-minute load (this command included) below cores - 0.5 and,
# now, fewer runnable tasks than cores (/proc/loadavg, read per query, ~20 us).
# FACEREG_THREADS=N fixes the count (1 in the workers of facereg._pool and of a local batch
# cluster, which already keep the cores busy).
_PARALLEL_QUERIES = 2000


def query_workers(count: int) -> int:
    """Threads for a kd-tree query of `count` points (``workers=`` of ``cKDTree.query``): 1 for
    small queries, ``FACEREG_THREADS`` when set, else 1 + the cores idle right now (at most 4
    in all; 1 on a busy machine, see above)."""
    import os

    if count < _PARALLEL_QUERIES:
        return 1
    setting = os.environ.get("FACEREG_THREADS", "")
    if setting.isdigit() and int(setting) >= 1:
        return int(setting)
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    cores = max(1, min(cores, 4))
    if cores == 1:
        return 1
    try:
        with open("/proc/loadavg", "rb") as stat:
            fields = stat.read().split()
        load, running = float(fields[0]), int(fields[3].split(b"/")[0])   # runnable: this one included
    except (OSError, ValueError, IndexError):
        return cores
    if load >= cores - 0.5:
        return 1
    return max(1, min(cores, 1 + cores - running))


def face_normals_unnormalized(vertices: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """(m, 3) cross products of two triangle edges; length = 2 x triangle area."""
    faces = np.asarray(faces)
    vertices = np.asarray(vertices)
    if faces.ndim == 2 and faces.shape[1] == 3 and vertices.ndim == 2 and vertices.shape[1] == 3 \
            and len(faces) >= 1024 and 4 * len(faces) >= len(vertices):
        # Many faces (a whole mesh): coordinate by coordinate, every gather and product on
        # contiguous 1-d arrays (the same operations on the same values as below, so the same bits;
        # 3-4x faster on the 35k fine triangles of a registration, ~170 calls per registration).
        # Few faces of a big mesh keep the row gathers: no transposed copy of all its vertices.
        x, y, z = np.ascontiguousarray(vertices.T)
        first, second, third = np.ascontiguousarray(faces.T)
        x0, y0, z0 = x[first], y[first], z[first]
        ax, ay, az = x[second] - x0, y[second] - y0, z[second] - z0
        bx, by, bz = x[third] - x0, y[third] - y0, z[third] - z0
        out = np.empty((len(faces), 3), dtype=ax.dtype)
        for column, (p, q, r, t) in enumerate(((ay, bz, az, by), (az, bx, ax, bz), (ax, by, ay, bx))):
            product = p * q
            product -= r * t
            out[:, column] = product
        return out
    if faces.ndim == 2 and faces.shape[1] == 3:
        # One gather per corner: contiguous (m, 3) rows instead of strided slices of an (m, 3, 3)
        # gather (the same differences, ~2.5x faster on the 35k fine triangles of a registration).
        first = vertices[faces[:, 0]]
        a, b = vertices[faces[:, 1]] - first, vertices[faces[:, 2]] - first
    else:
        corners = vertices[faces]
        a, b = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    # np.cross's own products and differences in its order (the same bits), without its axis
    # handling and temporaries (~30% faster on a scan's faces).
    out = np.empty_like(a)
    np.multiply(a[:, 1], b[:, 2], out=out[:, 0])
    out[:, 0] -= a[:, 2] * b[:, 1]
    np.multiply(a[:, 2], b[:, 0], out=out[:, 1])
    out[:, 1] -= a[:, 0] * b[:, 2]
    np.multiply(a[:, 0], b[:, 1], out=out[:, 2])
    out[:, 2] -= a[:, 1] * b[:, 0]
    return out


def corner_sum(values: NDArray, faces: NDArray) -> NDArray[np.floating]:
    """(m, d) the rows of float `values` (n, d) at each face's three corners added up: the same bits
    as ``values[faces].sum(axis=1)`` (numpy's reduction starts from 0.0, hence the first add, which
    only turns -0.0 into 0.0), 4-7x faster (no (m, 3, d) gather and no strided reduction)."""
    faces = np.asarray(faces)
    values = np.asarray(values)
    if values.ndim == 2 and 0 < values.shape[1] <= 4 and faces.ndim == 2 and len(faces) >= 1024 \
            and 4 * len(faces) >= len(values):
        # Many faces: column by column on contiguous 1-d arrays (the same additions, ~2x faster).
        first, second, third = np.ascontiguousarray(faces.T)
        out = np.empty((len(faces), values.shape[1]), dtype=values.dtype)
        for column, value in enumerate(np.ascontiguousarray(values.T)):
            total = value[first]
            total += 0.0
            total += value[second]
            total += value[third]
            out[:, column] = total
        return out
    out = values[faces[:, 0]]    # a new array (fancy index): summed into in place
    out += 0.0
    out += values[faces[:, 1]]
    out += values[faces[:, 2]]
    return out


def corner_any(mask: NDArray, faces: NDArray) -> NDArray[np.bool_]:
    """(m,) True where any of a face's corners is True in the vertex `mask` (n,) bool: the same as
    ``mask[faces].any(axis=1)``, ~6x faster (three 1-d gathers, no (m, 3) temporary and no
    reduction along its short rows)."""
    faces = np.asarray(faces)
    out = mask[faces[:, 0]]    # a new array (fancy index): combined in place
    out |= mask[faces[:, 1]]
    out |= mask[faces[:, 2]]
    return out


def corner_all(mask: NDArray, faces: NDArray) -> NDArray[np.bool_]:
    """(m,) True where all three of a face's corners are True in the vertex `mask` (n,) bool: the
    same as ``mask[faces].all(axis=1)``, as :func:`corner_any`."""
    faces = np.asarray(faces)
    out = mask[faces[:, 0]]
    out &= mask[faces[:, 1]]
    out &= mask[faces[:, 2]]
    return out


def corner_max(values: NDArray, faces: NDArray) -> NDArray:
    """(m,) the largest of a face's three corner `values` (n,) integers: ``values[faces].max(axis=1)``,
    ~6x faster."""
    faces = np.asarray(faces)
    out = values[faces[:, 0]]
    np.maximum(out, values[faces[:, 1]], out=out)
    np.maximum(out, values[faces[:, 2]], out=out)
    return out


def cell_keys(cells: NDArray) -> NDArray[np.int64]:
    """(n,) one int64 key per row of non-negative integer grid cells (n, 3), ordered as the rows
    sort lexicographically: a 1-D sort or unique of the keys groups the cells as the row-wise
    ``np.unique(cells, axis=0)`` would, several times cheaper."""
    dims = cells.max(axis=0) + 1 if len(cells) else np.ones(3, dtype=np.int64)
    return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]


def normalize_rows(vectors: NDArray) -> NDArray[np.float64]:
    """Unit rows; rows of length 0 stay zero vectors (not NaN) so kd-trees and writers accept them."""
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors, dtype=np.float64), where=length > 0)


def face_areas(vertices: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """(m,) triangle areas in mm^2."""
    return 0.5 * np.linalg.norm(face_normals_unnormalized(vertices, faces), axis=1)


def area_weighted_normal_sum(face_normals: NDArray, face_areas: NDArray) -> NDArray[np.float64]:
    """(3,) sum of unit face normals (m, 3) weighted by their areas (m,): not normalized."""
    return (face_normals * face_areas[:, None]).sum(axis=0)


def face_normals(vertices: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """(m, 3) unit face normals (zero for degenerate faces)."""
    return normalize_rows(face_normals_unnormalized(vertices, faces))


def vertex_face_incidence(faces: NDArray, vertex_count: int) -> "scipy.sparse.csr_matrix":
    """(n, m) sparse matrix with a 1 where vertex i is a corner of face j."""
    import scipy.sparse

    m = len(faces)
    return scipy.sparse.csr_matrix(
        (np.ones(3 * m), (faces.ravel(), np.repeat(np.arange(m), 3))), shape=(vertex_count, m))


def vertex_normals(vertices: NDArray, faces: NDArray, *, crosses: NDArray | None = None) -> NDArray[np.float64]:
    """(n, 3) area-weighted unit vertex normals; zero for vertices no face uses (`crosses`: the
    faces' :func:`face_normals_unnormalized` when the caller has them)."""
    # Per-coordinate bincount adds each vertex's face vectors in face order, exactly as the
    # (vertex x face) incidence product did, so the sums are bit-identical and need no scipy.
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    crosses = np.repeat(face_normals_unnormalized(vertices, faces) if crosses is None else crosses, 3, axis=0)
    corner = faces.ravel()
    summed = np.stack([np.bincount(corner, weights=crosses[:, d], minlength=n) for d in range(3)], axis=1)
    return normalize_rows(summed)


def _edge_keys(faces: NDArray) -> tuple[NDArray[np.int64], int]:
    """(3m,) one int64 key ``low * base + high`` per face edge (ab, bc, ca of each face), and `base`.

    Sorting the keys sorts the undirected edges lexicographically, like ``np.unique(axis=0)`` on
    the pairs, at the cost of a 1-D integer sort (about 20x faster than the row-wise unique).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    base = int(faces.max()) + 1 if faces.size else 1
    first, second = faces, faces[:, [1, 2, 0]]
    low, high = np.minimum(first, second).ravel(), np.maximum(first, second).ravel()
    return low * base + high, base


def sorted_unique(values: ArrayLike) -> NDArray:
    """``np.unique(values)`` (sorted distinct values of the flattened array) by one sort.

    numpy 2.3+ answers a plain ``np.unique`` of integers through a hash table that is 20-50x
    slower than sorting on arrays of 10^5-10^6 integers (1.5 s vs 0.03 s for 570k int64 here).
    """
    ordered = np.sort(np.asarray(values).ravel())
    if ordered.size == 0:
        return ordered
    keep = np.empty(ordered.size, dtype=bool)
    keep[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=keep[1:])
    return ordered[keep]


def _decode_edges(keys: NDArray[np.int64], base: int) -> NDArray[np.int64]:
    return np.stack([keys // base, keys % base], axis=1)


class EdgeTable(NamedTuple):
    """Undirected edges of a triangle mesh with the faces that use them."""

    edges: NDArray[np.int64]       # (e, 2) sorted pairs, lexicographic order (as unique_edges)
    face_edge: NDArray[np.int64]   # (m, 3) edge index of each face's edges ab, bc, ca
    face_count: NDArray[np.int64]  # (e,) faces using each edge (1 on the mesh boundary)


def edge_table(faces: NDArray) -> EdgeTable:
    """Unique edges, each face's edges as indices into them, and how many faces use each edge.

    One sort serves :func:`unique_edges`, :func:`boundary_edges` and per-face border tests.
    """
    keys, base = _edge_keys(faces)
    unique, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return EdgeTable(_decode_edges(unique, base), inverse.reshape(-1, 3).astype(np.int64),
                     counts.astype(np.int64))


def edge_counts(faces: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(e, 2) unique undirected edges (as :func:`unique_edges`) and (e,) faces using each.

    :func:`edge_table` without the faces' edge indices: one plain sort (no argsort), about twice
    as fast, for callers that only count (`facereg info`).
    """
    keys, base = _edge_keys(faces)
    ordered = np.sort(keys)
    if ordered.size == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    keep = np.empty(ordered.size, dtype=bool)
    keep[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=keep[1:])
    starts = np.flatnonzero(keep)
    counts = np.diff(np.append(starts, ordered.size))
    return _decode_edges(ordered[starts], base), counts.astype(np.int64)


def unique_edges(faces: NDArray) -> NDArray[np.int64]:
    """(e, 2) undirected edges (sorted pairs, lexicographic order), each once."""
    keys, base = _edge_keys(faces)
    return _decode_edges(sorted_unique(keys), base)


def boundary_edges(faces: NDArray) -> NDArray[np.int64]:
    """(b, 2) undirected edges used by exactly one face (lexicographic order)."""
    keys, base = _edge_keys(faces)
    unique, counts = np.unique(keys, return_counts=True)
    return _decode_edges(unique[counts == 1], base)


def border_neighbours(faces: NDArray) -> dict[int, list[int]]:
    """Each border vertex's neighbours along the border (:func:`boundary_edges`), for walking a
    mesh's openings (a registration's border: a few hundred edges, so a plain dict)."""
    neighbours: dict[int, list[int]] = {}
    for a, c in boundary_edges(faces).tolist():
        neighbours.setdefault(a, []).append(c)
        neighbours.setdefault(c, []).append(a)
    return neighbours


def vertex_adjacency(faces: NDArray, vertex_count: int, *, weights: NDArray | None = None,
                     edges: NDArray | None = None) -> "scipy.sparse.csr_matrix":
    """(n, n) symmetric sparse adjacency of the mesh edges (weights default to 1).

    `edges` : (e, 2), optional, the :func:`unique_edges` of `faces` when the caller has them.
    """
    import scipy.sparse

    edges = unique_edges(faces) if edges is None else edges
    data = np.ones(len(edges)) if weights is None else weights
    adjacency = scipy.sparse.coo_matrix((data, (edges[:, 0], edges[:, 1])),
                                        shape=(vertex_count, vertex_count))
    return (adjacency + adjacency.T).tocsr()


def uniform_laplacian(adjacency: "scipy.sparse.spmatrix") -> "scipy.sparse.csr_matrix":
    """(n, n) ``I - D^-1 A``, the uniform (umbrella) Laplacian of a sparse adjacency `A` (an
    isolated vertex keeps its own row: degree taken as at least 1)."""
    import scipy.sparse

    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
    n = adjacency.shape[0]
    return (scipy.sparse.identity(n, format="csr") - scipy.sparse.diags(1.0 / degree) @ adjacency).tocsr()


def edge_length_adjacency(vertices: NDArray, faces: NDArray, *, edges: NDArray | None = None
                          ) -> "scipy.sparse.csr_matrix":
    """(n, n) sparse adjacency whose values are edge lengths in mm (for Dijkstra)."""
    edges = unique_edges(faces) if edges is None else edges
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    # Coincident vertices would give 0, which scipy reads as "no edge": keep a tiny positive length.
    return vertex_adjacency(faces, len(vertices), weights=np.maximum(lengths, 1e-9), edges=edges)


def graph_component_labels(edges: NDArray, vertex_count: int) -> NDArray[np.int64]:
    """(n,) connected-component label of each vertex of the graph `edges` (e, 2).

    Labels are numbered by each component's smallest vertex (0 for the component of vertex 0),
    as ``scipy.sparse.csgraph.connected_components`` numbers them; computed by min-label hooking
    with pointer jumping in numpy (a few rounds of whole-array operations, no scipy import).
    """
    # Every root is its component's smallest vertex, so ranking the roots numbers components by it.
    _, labels = np.unique(graph_component_roots(edges, vertex_count), return_inverse=True)
    return labels.astype(np.int64).ravel()


def grow_rings(mask: NDArray, adjacency, rings: int) -> NDArray[np.bool_]:
    """(n,) bool: the vertices of `mask` (n,) and those within `rings` edges of them in the graph
    `adjacency` (n, n) (a symmetric scipy CSR matrix); a new array."""
    grown = np.array(mask, dtype=bool)
    for _ in range(rings):
        grown |= (adjacency @ grown.astype(np.float64)) > 0
    return grown


def vertex_set_patches(adjacency, index: NDArray, vertex_count: int) -> tuple[NDArray[np.int64], int, NDArray]:
    """The connected patches of the vertex set `index` (k,) in the graph `adjacency` (n, n) (a
    scipy CSR matrix): (k,) the patch of each of those vertices (:func:`graph_component_labels`),
    the number of patches, and (n,) the patch of every vertex (-1 outside the set)."""
    sub = adjacency[index][:, index].tocoo()
    label = graph_component_labels(np.column_stack([sub.row, sub.col]), len(index))
    count = int(label.max()) + 1 if len(label) else 0
    vertex_label = np.full(vertex_count, -1)
    vertex_label[index] = label
    return label, count, vertex_label


def graph_component_roots(edges: NDArray, vertex_count: int) -> NDArray[np.int64]:
    """(n,) the smallest vertex of each vertex's connected component of the graph `edges` (e, 2).

    :func:`graph_component_labels` before numbering: the components of a vertex set are counted
    as its vertices that are their own root.
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    root = np.arange(vertex_count, dtype=np.int64)
    u, v = edges[:, 0], edges[:, 1]
    while len(u):
        ru, rv = root[u], root[v]
        differ = ru != rv
        if not differ.any():
            break
        u, v, ru, rv = u[differ], v[differ], ru[differ], rv[differ]
        # Hook the larger root under the smaller one; then flatten every chain to its root.
        np.minimum.at(root, np.maximum(ru, rv), np.minimum(ru, rv))
        while True:
            jumped = root[root]
            if np.array_equal(jumped, root):
                break
            root = jumped
    return root


def boundary_loop_count(faces: NDArray, vertex_count: int, *, boundary: NDArray | None = None) -> int:
    """Number of connected chains of boundary edges (holes plus the outer border).

    `boundary` : (b, 2), optional, the :func:`boundary_edges` of `faces` when the caller has them.
    """
    edges = boundary_edges(faces) if boundary is None else boundary
    if len(edges) == 0:
        return 0
    labels = graph_component_labels(edges, vertex_count)
    return len(sorted_unique(labels[sorted_unique(edges)]))


def connected_component_labels(faces: NDArray, vertex_count: int, *, edges: NDArray | None = None
                               ) -> NDArray[np.int64]:
    """(n,) component label per vertex (vertices used by no face get their own label), numbered
    by each component's smallest vertex.

    `edges` : (e, 2), optional, the :func:`unique_edges` of `faces` when the caller has them.
    """
    return graph_component_labels(unique_edges(faces) if edges is None else edges, vertex_count)


def degenerate_face_mask(vertices: NDArray, faces: NDArray, *, min_area_mm2: float = 1e-10
                         ) -> NDArray[np.bool_]:
    """(m,) True for faces with a repeated index or (near) zero area."""
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    return repeated | (face_areas(vertices, faces) <= min_area_mm2)


class SimilarityFit(NamedTuple):
    """A similarity transform x -> scale * rotation @ x + translation."""

    matrix: NDArray[np.float64]   # (4, 4), maps source points onto target points
    scale: float
    rotation: NDArray[np.float64]  # (3, 3) proper rotation
    translation: NDArray[np.float64]  # (3,)
    rms_mm: float                 # weighted RMS residual after alignment


def similarity_align(source: ArrayLike, target: ArrayLike, *, weights: ArrayLike | None = None,
                     allow_scale: bool = True) -> SimilarityFit:
    """Least-squares similarity (or rigid) transform taking `source` onto `target` (Umeyama 1991).

    Parameters
    ----------
    source, target : (n, 3) float
        Corresponding points; row i of each is the same point.
    weights : (n,) float, optional
        Non-negative weight per pair (robust refits pass down-weighted outliers).
    allow_scale : bool
        Fit one uniform scale too (inputs of unknown unit); False gives a rigid fit.
    """
    source = as_points(source, name="source")
    target = as_points(target, name="target", count=len(source))
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    s0, t0 = source - mu_s, target - mu_t
    covariance = (t0 * w[:, None]).T @ s0
    u, sigma, vt = np.linalg.svd(covariance)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    rotation = (u * d) @ vt
    variance = float(w @ (s0 ** 2).sum(axis=1))
    scale = float((sigma * d).sum() / variance) if allow_scale and variance > 0 else 1.0
    translation = mu_t - scale * rotation @ mu_s
    matrix = np.eye(4)
    matrix[:3, :3] = scale * rotation
    matrix[:3, 3] = translation
    residual = target - (scale * source @ rotation.T + translation)
    rms = float(np.sqrt(w @ (residual ** 2).sum(axis=1)))
    return SimilarityFit(matrix, scale, rotation, translation, rms)


def transform_points(points: ArrayLike, matrix: ArrayLike) -> NDArray[np.float64]:
    """Apply a (4, 4) homogeneous transform to (n, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    matrix = np.asarray(matrix, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def transform_vectors(vectors: ArrayLike, matrix: ArrayLike) -> NDArray[np.float64]:
    """Rotate (n, 3) direction vectors by a (4, 4) transform's linear part, renormalised."""
    return normalize_rows(np.asarray(vectors, dtype=np.float64) @ np.asarray(matrix)[:3, :3].T)


def barycentric_coordinates(points: NDArray, triangles: NDArray) -> NDArray[np.float64]:
    """(n, 3) barycentric coordinates of points (n, 3) in triangles (n, 3, 3), projected to the plane."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    denom = d00 * d11 - d01 * d01
    denom = np.where(np.abs(denom) > 1e-30, denom, 1e-30)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    return np.stack([1.0 - v - w, v, w], axis=1)


def sample_texture(texture: NDArray, uv: NDArray) -> NDArray[np.float64]:
    """Bilinear colour of `texture` (h, w, c) uint8 at `uv` (n, 2) in [0, 1] (v up); (n, c) in [0, 1].

    UVs outside [0, 1] are clamped to the border pixels.
    """
    height, width = texture.shape[:2]
    x = np.clip(uv[:, 0], 0.0, 1.0) * (width - 1)
    y = (1.0 - np.clip(uv[:, 1], 0.0, 1.0)) * (height - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, width - 2 if width > 1 else 0)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, height - 2 if height > 1 else 0)
    x1 = np.minimum(x0 + 1, width - 1)
    y1 = np.minimum(y0 + 1, height - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    image = texture.reshape(height * width, -1)

    def texel(y, x):   # gather first, convert after: the same values without a float copy of the image
        # one flat np.take of whole pixels: several times faster than the 2-d fancy index image[y, x]
        return np.take(image, y * width + x, axis=0).astype(np.float64) / 255.0

    top = texel(y0, x0) * (1 - fx) + texel(y0, x1) * fx
    bottom = texel(y1, x0) * (1 - fx) + texel(y1, x1) * fx
    return top * (1 - fy) + bottom * fy


def split_uv_seams(faces: ArrayLike, face_uv: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                                                  NDArray[np.int64]]:
    """Per-vertex indexing for per-corner UVs: one output vertex per distinct (vertex, uv) pair.

    GPUs, glTF and the browser viewer need one UV per vertex; scans have seams.

    Parameters
    ----------
    faces, face_uv : (m, 3) int
        Vertex and UV index of each triangle corner.

    Returns
    -------
    new_faces : (m, 3) int64
        Faces indexing the split vertices.
    source_vertex : (n',) int64
        Input vertex each split vertex copies (positions, normals, morph displacements).
    source_uv : (n',) int64
        UV index each split vertex takes.
    """
    faces = np.asarray(faces, dtype=np.int64)
    face_uv = np.asarray(face_uv, dtype=np.int64)
    pairs = np.stack([faces.ravel(), face_uv.ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return inverse.reshape(faces.shape).astype(np.int64), unique[:, 0].copy(), unique[:, 1].copy()
