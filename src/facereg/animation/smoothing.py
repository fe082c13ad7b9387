"""Crease-aware smoothing of displacement fields (transfer and caricature), and their roughness.

A displacement field ``D`` (one 3-vector per vertex of a registered neutral) carries the
registration noise of the faces it was measured on: a vertex a little off along the surface on one
scan and not on the other gives a motion that zig-zags from vertex to vertex. Added to a neutral
(transfer) or multiplied by a caricature factor, it shows as a sawtooth lip, streaks and cracks.
:func:`smooth_displacements` low-passes the field, never the geometry, with a few Taubin steps
(Taubin 1995, "A signal processing approach to fair surface design": a Laplacian step ``lambda``
followed by an inflating step ``mu``, so the motion's amplitude is not shrunk the way plain
Laplacian smoothing shrinks it) of a weighted umbrella operator on the neutral:

- an edge's weight falls with the angle between its two vertices' normals on the neutral,
  ``exp(-(angle / crease_deg)^2)``, so the field is not averaged across real creases (lip line,
  nasolabial fold, eyelids, nostril rims), where the motion may legitimately change abruptly;
- a vertex of the mesh border (inner lip contour, eye openings, the face's rim) averages with its
  border neighbours only, so the opening of a mouth or an eye is not smeared into the lips or lids
  and the rim's motion is not pulled inward.

:func:`displacement_roughness` is the figure the smoothing is judged by: per vertex, the length of
the umbrella Laplacian of the field (the field minus the mean of its neighbours, mm).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg._validate import as_faces, as_points

#: Default number of Taubin step pairs.
SMOOTHING_STEPS = 4
#: Default crease angle (degrees) between neighbouring vertex normals at which an edge's weight is 1/e.
CREASE_DEG = 25.0
#: Taubin's shrinking and inflating step factors (pass band about 0.1 of the umbrella spectrum).
TAUBIN_LAMBDA = 0.5
TAUBIN_MU = -0.53


def smoothing_operator(neutral: ArrayLike, faces: ArrayLike, *,
                       crease_deg: float = CREASE_DEG) -> scipy.sparse.csr_matrix:
    """(n, n) row-stochastic crease-aware averaging operator on the neutral (see the module notes).

    Parameters
    ----------
    neutral : (n, 3) float
        The registered neutral the displacements belong to, mm.
    faces : (m, 3) int
        Its triangles.
    crease_deg : float
        Angle between the two ends' vertex normals at which an edge weighs 1/e; an edge at twice
        that angle weighs 0.02. Must be > 0.

    Returns
    -------
    (n, n) sparse float
        Row i holds vertex i's neighbour weights summing to 1; a vertex without usable neighbour
        (isolated, or every edge across a sharp crease) keeps its own value (row = e_i).
    """
    neutral = as_points(neutral, name="neutral")
    n = len(neutral)
    faces = as_faces(faces, vertex_count=n)
    if not crease_deg > 0:
        raise ValueError(f"crease_deg must be > 0, got {crease_deg}")
    edges = geometry.unique_edges(faces)
    edges = edges[edges[:, 0] != edges[:, 1]]
    normals = geometry.vertex_normals(neutral, faces)
    cosine = np.clip(np.einsum("ij,ij->i", normals[edges[:, 0]], normals[edges[:, 1]]), -1.0, 1.0)
    weight = np.exp(-(np.degrees(np.arccos(cosine)) / crease_deg) ** 2)
    border_edges = geometry.boundary_edges(faces)
    border = np.zeros(n, dtype=bool)
    border[border_edges.ravel()] = True
    on_border = np.zeros(len(edges), dtype=bool)
    if len(border_edges):
        keys = np.sort(edges, axis=1) @ np.array([n, 1], dtype=np.int64)
        on_border = np.isin(keys, np.sort(border_edges, axis=1) @ np.array([n, 1], dtype=np.int64))
    # Edge i -> j counts for row i unless i is on the border and the edge is not (the border rule).
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    columns = np.concatenate([edges[:, 1], edges[:, 0]])
    weights = np.tile(weight, 2) * ~(border[rows] & ~np.tile(on_border, 2))
    matrix = scipy.sparse.coo_matrix((weights, (rows, columns)), shape=(n, n)).tocsr()
    total = np.asarray(matrix.sum(axis=1)).ravel()
    alone = total <= 1e-12
    matrix = scipy.sparse.diags(np.where(alone, 0.0, 1.0 / np.where(alone, 1.0, total))) @ matrix
    return (matrix + scipy.sparse.diags(alone.astype(np.float64))).tocsr()


def smooth_displacements(displacements: ArrayLike, neutral: ArrayLike, faces: ArrayLike, *,
                         steps: int = SMOOTHING_STEPS, crease_deg: float = CREASE_DEG,
                         operator: scipy.sparse.spmatrix | None = None) -> NDArray[np.float64]:
    """Displacements low-passed over the neutral with crease-aware Taubin steps (module notes).

    Parameters
    ----------
    displacements : (k, n, 3) or (n, 3) float
        Per-vertex motions, mm (e.g. transferred expressions, a caricature's difference).
    neutral : (n, 3) float
        The registered face they are added to, mm; its normals define the creases.
    faces : (m, 3) int
    steps : int
        Taubin step pairs (0 returns a copy). Each pair damps the zig-zag from one vertex to the
        next to about a tenth and leaves motions varying over 10 or more edges nearly unchanged.
    crease_deg : float
        See :func:`smoothing_operator`.
    operator : (n, n) sparse, optional
        A :func:`smoothing_operator` of this neutral made before.

    Returns
    -------
    Array of the shape of `displacements` (a new array; the input is not modified).
    """
    neutral = as_points(neutral, name="neutral")
    values = np.asarray(displacements, dtype=np.float64)
    n = len(neutral)
    if values.shape[-2:] != (n, 3):
        raise ValueError(f"displacements must have shape (k, {n}, 3) or ({n}, 3), got {values.shape}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    stack = values.reshape(-1, n, 3)
    flat = np.ascontiguousarray(stack.transpose(1, 0, 2).reshape(n, -1))     # (n, 3k): one product per step
    if steps and flat.size:
        if operator is None:
            operator = smoothing_operator(neutral, faces, crease_deg=crease_deg)
        for _ in range(steps):
            for factor in (TAUBIN_LAMBDA, TAUBIN_MU):
                flat = flat + factor * (operator @ flat - flat)
    return flat.reshape(n, -1, 3).transpose(1, 0, 2).reshape(values.shape).copy()


def displacement_roughness(displacements: ArrayLike, faces: ArrayLike) -> NDArray[np.float64]:
    """Per-vertex roughness (mm): length of the uniform umbrella Laplacian of the displacement field.

    Parameters
    ----------
    displacements : (k, n, 3) or (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    (k, n) or (n,) float
        ``|D_i - mean of D_j over i's neighbours j|``; 0 at isolated vertices.
    """
    values = np.asarray(displacements, dtype=np.float64)
    n = values.shape[-2]
    faces = as_faces(faces, vertex_count=n)
    adjacency = geometry.vertex_adjacency(faces, n).tocsr()
    adjacency.setdiag(0.0)
    adjacency.eliminate_zeros()
    adjacency.data[:] = 1.0
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    average = scipy.sparse.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1.0), 0.0)) @ adjacency
    stack = values.reshape(-1, n, 3)
    rough = np.stack([np.linalg.norm(np.where(degree[:, None] > 0, d - average @ d, 0.0), axis=1) for d in stack])
    return rough.reshape(values.shape[:-1])


__all__ = ["CREASE_DEG", "SMOOTHING_STEPS", "displacement_roughness", "smooth_displacements", "smoothing_operator"]
