"""Robust principal curvatures, HK classes (paper Table I) and the mu_HK attribute.

Raw scans carry ~0.1 mm of noise at ~1 mm vertex spacing. One-ring operators (angle defect,
cotangent Laplacian) divide that noise by edge length squared and give chance-level signs, so
curvature here comes from a weighted quadric fitted over a metric ball of ~12 mm (Besl & Jain's
HK map, as used by Colombo et al. [17]).

Sign convention
---------------
Normals point out of the face (the mesh's winding, area-weighted vertex normals). A surface that
bulges towards its normal (sphere seen from outside, nose tip) has negative principal curvatures:
a sphere of radius R has k1 = k2 = -1/R, H = -1/R, K = 1/R^2. This is the paper's Table I
(H < 0, K > 0 = elliptical convex). k1 >= k2 always; H = (k1 + k2) / 2 and K = k1 k2, in 1/mm
and 1/mm^2.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facereg import geometry
from facereg._validate import as_faces, as_points

# HK classes. Table I of the paper is the four signed classes 1-4; 0 and 5-7 are the
# Besl-Jain types where a principal curvature or H is below `flat_threshold`.
FLAT = 0                 # both principal curvatures ~ 0 (plane)
ELLIPTIC_CONVEX = 1      # H < 0, K > 0: peak (nose tip, chin, cheek bones)
ELLIPTIC_CONCAVE = 2     # H > 0, K > 0: pit (eye sockets, nostrils)
HYPERBOLIC_CONVEX = 3    # H < 0, K < 0: saddle ridge (nose bridge)
HYPERBOLIC_CONCAVE = 4   # H > 0, K < 0: saddle valley (sides of the nose, mouth corners)
PARABOLIC_CONVEX = 5     # one curvature ~ 0, the other < 0: ridge (cylinder seen from outside)
PARABOLIC_CONCAVE = 6    # one curvature ~ 0, the other > 0: valley
MINIMAL_SADDLE = 7       # K < 0 with |H| ~ 0: symmetric saddle

DEFAULT_FLAT_THRESHOLD = 1.0 / 200.0   # 1/mm: radius of curvature > 200 mm counts as flat


def _principal(H: NDArray, K: NDArray) -> tuple[NDArray, NDArray]:
    """Principal curvatures k1 >= k2 = H +- sqrt(max(H^2 - K, 0)) from mean and Gaussian curvature."""
    spread = np.sqrt(np.maximum(H * H - K, 0.0))
    return H + spread, H - spread


class Curvatures(NamedTuple):
    k1: NDArray[np.float64]   # (n,) maximal principal curvature, 1/mm (k1 >= k2)
    k2: NDArray[np.float64]   # (n,) minimal principal curvature, 1/mm
    H: NDArray[np.float64]    # (n,) mean curvature (k1 + k2) / 2, 1/mm; < 0 where convex
    K: NDArray[np.float64]    # (n,) Gaussian curvature k1 k2, 1/mm^2
    d1: NDArray[np.float64]   # (n, 3) unit direction of k1 (tangent to the surface)
    d2: NDArray[np.float64]   # (n, 3) unit direction of k2


def _subsample(points: NDArray, spacing: float) -> NDArray[np.int64]:
    """Indices of one point per cubic cell of side `spacing` (a cheap Poisson-disk stand-in)."""
    cells = np.floor((points - points.min(axis=0)) / spacing).astype(np.int64)
    # One int64 key per cell: a 1-D unique is ~5x cheaper than np.unique(axis=0) (same first indices).
    _, first = np.unique(geometry.cell_keys(cells), return_index=True)
    return np.sort(first)


def _tangent_frames(normals: NDArray) -> tuple[NDArray, NDArray]:
    """Two unit tangents (n, 3) orthogonal to each unit normal and to each other."""
    helper = np.where(np.abs(normals[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = geometry.normalize_rows(np.cross(normals, helper))
    t2 = np.cross(normals, t1)
    return t1, t2


def _weighted_quadric_fit(u: NDArray, v: NDArray, w: NDArray, weight: NDArray) -> NDArray[np.float64]:
    """(n, 6) coefficients (a, b, c, d, e, f) of w = a u^2 + b uv + c v^2 + d u + e v + f per row.

    The normal equations are built from the weighted moments sum(weight u^i v^j), i + j <= 4,
    rather than from an (n, k, 6) design matrix: 15 + 6 reductions of (n, k) arrays, a third of
    the memory traffic of the batched matrix product.
    """
    powers_u = [np.ones_like(u), u, u * u]
    powers_u += [powers_u[2] * u, powers_u[2] * powers_u[2]]
    powers_v = [np.ones_like(v), v, v * v]
    powers_v += [powers_v[2] * v, powers_v[2] * powers_v[2]]
    moments = {}
    for i in range(5):
        weighted_u = weight * powers_u[i]
        for j in range(5 - i):
            moments[i, j] = (weighted_u * powers_v[j]).sum(axis=1) if j else weighted_u.sum(axis=1)
    exponents = [(2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0)]    # monomials of a..f
    n = len(u)
    normal_matrix = np.empty((n, 6, 6))
    for row, (i1, j1) in enumerate(exponents):
        for col, (i2, j2) in enumerate(exponents):
            normal_matrix[:, row, col] = moments[i1 + i2, j1 + j2]
    weighted_w = weight * w
    rhs = np.stack([(weighted_w * powers_u[i] * powers_v[j]).sum(axis=1) for i, j in exponents], axis=1)
    # A whisper of ridge keeps one-sided border balls solvable; it is ~1e-9 of a full ball's weight.
    normal_matrix += 1e-9 * np.eye(6) * (moments[0, 0][:, None, None] + 1.0)
    return np.linalg.solve(normal_matrix, rhs[:, :, None])[:, :, 0]


def _vertex_normals_at(vertices: NDArray, faces: NDArray, index: NDArray) -> NDArray[np.float64]:
    """``geometry.vertex_normals(vertices, faces)[index]`` from the faces around those vertices
    alone: each vertex's face vectors are added in the same (face) order, the same sums."""
    mark = np.zeros(len(vertices), dtype=bool)
    mark[index] = True
    return geometry.vertex_normals(vertices, faces[geometry.corner_any(mark, faces)])[index]


def principal_curvatures(vertices: ArrayLike, faces: ArrayLike, *, radius_mm: float = 12.0,
                         max_neighbors: int = 128, normals: ArrayLike | None = None,
                         vertex_mask: ArrayLike | None = None) -> Curvatures:
    """Principal curvatures by weighted quadric fitting over a metric ball (robust to scanner noise).

    For every vertex, the points of a ball of `radius_mm` are expressed in its tangent frame
    (u, v along the surface, w along the normal) and ``w = a u^2 + b uv + c v^2 + d u + e v + f``
    is fitted by weighted least squares (weights ``(1 - (r / radius)^2)^2``). The linear terms absorb
    a tilted or noisy vertex normal, so curvatures follow from the exact graph-surface formulas
    at the vertex. To keep the cost fixed on dense scans, the ball is sampled from the vertices
    thinned to about ``radius_mm / 4`` spacing (one per cubic cell), nearest `max_neighbors`
    first (~50-60 in a ball on a smooth surface).

    Parameters
    ----------
    vertices : (n, 3) float
        Positions in mm.
    faces : (m, 3) int
        Triangles; their winding orients the normals (see the module's sign convention).
    radius_mm : float
        Ball radius. 10-15 mm suits faces: large against 0.1 mm noise, small against a nose.
    max_neighbors : int
        Cap on the points per ball.
    normals : (n, 3) float, optional
        Outward unit normals to use for the frames (default: area-weighted vertex normals).
    vertex_mask : (n,) bool, optional
        Compute only at these vertices (the balls still use every vertex); the others get zero.
        The cost scales with the masked area, e.g. the surroundings of a few landmarks.

    Returns
    -------
    Curvatures
        k1, k2, H, K (n,) and directions d1, d2 (n, 3). Vertices with fewer than 6 points in
        their ball (isolated or used by no face) get zero curvature.

    Notes
    -----
    50k vertices take ~0.5 s on one core (libigl ``principal_curvature`` with a ball of 10
    edge lengths takes ~2.5 s and accepts only an integer radius in edge lengths).
    """
    vertices = as_points(vertices, name="vertices")
    faces = as_faces(faces, vertex_count=len(vertices))
    if radius_mm <= 0:
        raise ValueError(f"radius_mm must be positive, got {radius_mm}")
    n = len(vertices)
    if normals is not None:   # (default: the vertex normals, at the fit centres only, below)
        normals = geometry.normalize_rows(as_points(normals, name="normals", count=n))
    used = np.zeros(n, dtype=bool)
    used[faces.ravel()] = True

    used_index = np.flatnonzero(used)
    wanted = used.copy()
    if vertex_mask is not None:
        wanted &= np.asarray(vertex_mask, dtype=bool).reshape(n)
    wanted_index = np.flatnonzero(wanted)
    if len(wanted_index) == 0:
        zeros = np.zeros(n)
        return Curvatures(zeros, zeros.copy(), zeros.copy(), zeros.copy(), np.zeros((n, 3)), np.zeros((n, 3)))
    # Fits are made at centres ~radius/4 apart and each vertex reads the quadric of its nearest
    # centre at its own position (exact derivatives of that patch there): curvature at a 12 mm
    # scale varies little over 3 mm, and this is ~6x cheaper than one fit per vertex of a dense scan.
    centre_index = wanted_index[_subsample(vertices[wanted_index], radius_mm / 4.0)]
    pool = vertices[used_index[_subsample(vertices[used_index], radius_mm / 6.0)]]
    centres = vertices[centre_index]
    centre_normals = normals[centre_index] if normals is not None else _vertex_normals_at(vertices, faces, centre_index)
    k = int(min(max_neighbors, len(pool)))
    distance, neighbor = cKDTree(pool).query(centres, k=k, distance_upper_bound=radius_mm,
                                             workers=geometry.query_workers(len(centres)))
    distance = distance.reshape(len(centres), k)
    valid = np.isfinite(distance)
    neighbor = np.where(valid, neighbor.reshape(len(centres), k), 0)

    t1, t2 = _tangent_frames(centre_normals)
    offsets = pool[neighbor] - centres[:, None, :]                     # (c, k, 3)
    u = np.einsum("nkd,nd->nk", offsets, t1) / radius_mm               # scaled for conditioning
    v = np.einsum("nkd,nd->nk", offsets, t2) / radius_mm
    w = np.einsum("nkd,nd->nk", offsets, centre_normals) / radius_mm
    del offsets
    weight = np.where(valid, (1.0 - np.minimum(distance / radius_mm, 1.0) ** 2) ** 2, 0.0)
    coefficients = _weighted_quadric_fit(u, v, w, weight)
    support = valid.sum(axis=1)

    # Evaluated at the wanted vertices only (the others get zero anyway): with a mask around a
    # few landmarks this is a small share of the mesh.
    _, nearest = cKDTree(centres).query(vertices[wanted_index], workers=geometry.query_workers(len(wanted_index)))
    t1, t2, frame_normals = t1[nearest], t2[nearest], centre_normals[nearest]
    local = (vertices[wanted_index] - centres[nearest]) / radius_mm
    u0, v0 = np.einsum("nd,nd->n", local, t1), np.einsum("nd,nd->n", local, t2)
    a, b, c, d, e = coefficients[nearest, :5].T
    # Derivatives of the patch at (u0, v0), back in mm: w_mm = r w(u_mm / r, v_mm / r), so
    # first derivatives are unchanged and second ones scale by 1/r.
    fx, fy = 2.0 * a * u0 + b * v0 + d, b * u0 + 2.0 * c * v0 + e
    fxx, fxy, fyy = 2.0 * a / radius_mm, b / radius_mm, 2.0 * c / radius_mm

    E, F, G = 1.0 + fx * fx, fx * fy, 1.0 + fy * fy
    root = np.sqrt(1.0 + fx * fx + fy * fy)
    L, M, N = fxx / root, fxy / root, fyy / root
    det_first = E * G - F * F
    K = (L * N - M * M) / det_first
    H = (E * N - 2.0 * F * M + G * L) / (2.0 * det_first)
    k1, k2 = _principal(H, K)

    # Direction of k1 solves (II - k1 I) x = 0; take the better-conditioned row of the 2x2 system.
    row_a = np.stack([M - k1 * F, -(L - k1 * E)], axis=1)
    row_b = np.stack([N - k1 * G, -(M - k1 * F)], axis=1)
    param = np.where((np.linalg.norm(row_a, axis=1) >= np.linalg.norm(row_b, axis=1))[:, None],
                     row_a, row_b)
    umbilic = np.linalg.norm(param, axis=1) < 1e-12
    param[umbilic] = [1.0, 0.0]
    surface_normal = geometry.normalize_rows(frame_normals - fx[:, None] * t1 - fy[:, None] * t2)
    d1 = geometry.normalize_rows(param[:, [0]] * (t1 + fx[:, None] * frame_normals)
                                 + param[:, [1]] * (t2 + fy[:, None] * frame_normals))
    d2 = geometry.normalize_rows(np.cross(surface_normal, d1))

    bad = (support[nearest] < 6) | ~np.isfinite(H) | ~np.isfinite(K)
    out = []
    for array in (k1, k2, H, K, d1, d2):
        array[bad] = 0.0
        full = np.zeros((n,) + array.shape[1:])
        full[wanted_index] = array
        out.append(full)
    return Curvatures(*out)


def hk_classes(H: ArrayLike, K: ArrayLike, *, flat_threshold: float = DEFAULT_FLAT_THRESHOLD
               ) -> NDArray[np.int64]:
    """HK class per vertex: Table I of the paper, plus flat/parabolic/saddle types near zero.

    A principal curvature k (from ``k = H +- sqrt(H^2 - K)``) counts as zero when
    ``|k| < flat_threshold`` and the mean curvature when ``|H| < flat_threshold / 2``. Then:
    both zero -> FLAT (0); same sign -> ELLIPTIC_CONVEX (1, H < 0) or ELLIPTIC_CONCAVE (2, H > 0);
    opposite signs -> HYPERBOLIC_CONVEX (3, H < 0), HYPERBOLIC_CONCAVE (4, H > 0) or MINIMAL_SADDLE
    (7, H ~ 0); one zero -> PARABOLIC_CONVEX (5) or PARABOLIC_CONCAVE (6). With
    ``flat_threshold=0`` only the four classes of Table I occur (ties aside).

    Parameters
    ----------
    H, K : (n,) float
        Mean (1/mm) and Gaussian (1/mm^2) curvature, sign convention of this module.
    flat_threshold : float
        Curvature (1/mm) below which a direction counts as flat; default 1/200 mm.
    """
    H = np.asarray(H, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if H.shape != K.shape:
        raise ValueError(f"H and K must have the same shape, got {H.shape} and {K.shape}")
    k1, k2 = _principal(H, K)
    t = float(flat_threshold)
    s1 = np.where(k1 > t, 1, np.where(k1 < -t, -1, 0))
    s2 = np.where(k2 > t, 1, np.where(k2 < -t, -1, 0))
    concave = H > 0
    h_zero = np.abs(H) < t / 2 if t > 0 else np.zeros(H.shape, dtype=bool)
    classes = np.full(H.shape, FLAT, dtype=np.int64)
    elliptic = (s1 * s2 > 0)
    hyperbolic = (s1 * s2 < 0)
    parabolic = (s1 * s2 == 0) & ((s1 != 0) | (s2 != 0))
    classes[elliptic] = np.where(concave[elliptic], ELLIPTIC_CONCAVE, ELLIPTIC_CONVEX)
    classes[hyperbolic] = np.where(h_zero[hyperbolic], MINIMAL_SADDLE,
                                   np.where(concave[hyperbolic], HYPERBOLIC_CONCAVE, HYPERBOLIC_CONVEX))
    classes[parabolic] = np.where(concave[parabolic], PARABOLIC_CONCAVE, PARABOLIC_CONVEX)
    return classes


HK_ATTRIBUTE_KINDS = ("soft-class", "shape-index", "scaled-hk")


def hk_attribute(H: ArrayLike, K: ArrayLike, *, kind: str = "shape-index",
                 curvature_scale_mm: float = 20.0) -> NDArray[np.float64]:
    """The mu_HK vector per vertex, for the appearance distance d_A_HK (paper eq. 2).

    kind:

    ``"shape-index"`` (default), (n, 2): Koenderink's shape index
        ``(2/pi) arctan((k1 + k2) / (k1 - k2))`` in [-1, 1] (-1 = cap, convex in this module's
        convention; 0 = saddle or flat; +1 = cup) and ``tanh(curvedness s)`` in [0, 1), with
        curvedness ``sqrt((k1^2 + k2^2) / 2)``. The shape index runs continuously through the
        classes of Table I and does not depend on size, so two people's noses agree.
    ``"soft-class"``, (n, 2) in [0, 1]: a smooth version of Table I,
        ``(sigmoid(-H s), sigmoid(sign(K) sqrt|K| s))`` with ``s = curvature_scale_mm``: the
        probability-like degree of being convex and of being elliptic. Points in the same Table I
        class at clear curvature are ~0 apart, opposite classes ~1 apart; near-flat points sit in
        the middle instead of flipping class on noise.
    ``"scaled-hk"``, (n, 2): ``(H s, sign(K) sqrt|K| s)``, unbounded.

    `curvature_scale_mm` is the radius of curvature that counts as clearly curved (a sphere of
    that radius gives tanh(1) = 0.76 curvedness, sigmoid(1) = 0.73 soft-class entries).

    Measured choice (james.obj against the menpo3d template, two people, 68 iBUG landmarks,
    12 mm balls): the probability that a landmark's true counterpart is closer in mu_HK than a
    wrong landmark is 0.765 for shape-index (s = 20 mm), 0.749 for scaled-hk, 0.746 for
    soft-class and 0.63 for the hard Table I class (one-hot); 15 mm balls give 0.785 / 0.781 /
    0.778. The Table I class itself agrees on 54 % of the landmark pairs (59 % at 15 mm).
    """
    H = np.asarray(H, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if H.shape != K.shape:
        raise ValueError(f"H and K must have the same shape, got {H.shape} and {K.shape}")
    s = float(curvature_scale_mm)
    root_k = np.sign(K) * np.sqrt(np.abs(K))
    if kind == "soft-class":
        return np.stack([_sigmoid(-H * s), _sigmoid(root_k * s)], axis=1)
    if kind == "shape-index":
        k1, k2 = _principal(H, K)
        shape_index = (2.0 / np.pi) * np.arctan2(k1 + k2, k1 - k2)
        curvedness = np.sqrt((k1 * k1 + k2 * k2) / 2.0)
        return np.stack([shape_index, np.tanh(curvedness * s)], axis=1)
    if kind == "scaled-hk":
        return np.stack([H * s, root_k * s], axis=1)
    raise ValueError(f"kind must be one of {HK_ATTRIBUTE_KINDS}, got {kind!r}")


def _sigmoid(x: NDArray) -> NDArray[np.float64]:
    return 0.5 * (1.0 + np.tanh(0.5 * x))
