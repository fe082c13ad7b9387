"""Which registered vertices carry real motion, and smooth filling of the ones that do not.

A registered vertex flagged OUTSIDE (:data:`facereg.registration.OUTSIDE`: no scan surface under it,
at a border, a hole or the occluded side of a turned head) sits on the smooth coarse surface over
the base triangles, not on the face: its position, and so its displacement ``M^k = V_k - V_0``,
is not a measurement. A displacement is reliable only where the vertex is on the scan in both
the expression and the neutral. Unreliable displacements are replaced by the harmonic
interpolation of the reliable ones (the discrete Laplace equation on the mesh graph, with the
reliable vertices as Dirichlet constraints), and unreliable vertices get weight 0 in rigid
alignment; FALLBACK vertices (closest point, no ray hit: near borders) get a lower weight.

The fill uses the uniform (graph) Laplacian, which the regular subdivision topology suits, and
factorises one sparse matrix per mask of unknown vertices (:class:`HarmonicFill` caches them).
A group of unknown vertices with no reliable vertex in reach gets zero displacement (no motion).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg._validate import as_faces
from facereg.registration import FALLBACK, OUTSIDE, PROJECTED

#: Alignment weight of a FALLBACK vertex (on the scan, but by closest point near a border).
FALLBACK_WEIGHT = 0.25


def _as_status(status: ArrayLike, n: int | None = None) -> NDArray[np.uint8]:
    status = np.asarray(status)
    if status.ndim != 1 or (n is not None and len(status) != n):
        raise ValueError(f"status must have shape ({n},), got {status.shape}")
    return status.astype(np.uint8, copy=False)


def reliable_vertices(*statuses: ArrayLike | None) -> NDArray[np.bool_] | None:
    """(n,) True where no status flags OUTSIDE; None when every status is None (no information).

    Pass the neutral's and the expression's status: a displacement needs both ends on the scan.
    """
    known = [_as_status(s) for s in statuses if s is not None]
    if not known:
        return None
    n = len(known[0])
    reliable = np.ones(n, dtype=bool)
    for status in known:
        reliable &= (_as_status(status, n) & OUTSIDE) == 0
    return reliable


def vertex_weights(*statuses: ArrayLike | None, fallback_weight: float = FALLBACK_WEIGHT) -> NDArray[np.float64] | None:
    """(n,) alignment weight per vertex from status flags: 1 projected, `fallback_weight` fallback, 0 outside.

    The weights of several statuses multiply (a vertex must be good in both scans). Vertices with
    neither PROJECTED nor FALLBACK nor OUTSIDE set (e.g. a bare BASE flag) count as projected.
    None when every status is None.
    """
    known = [_as_status(s) for s in statuses if s is not None]
    if not known:
        return None
    if not 0.0 <= fallback_weight <= 1.0:
        raise ValueError(f"fallback_weight must be in [0, 1], got {fallback_weight}")
    n = len(known[0])
    weights = np.ones(n)
    for status in known:
        status = _as_status(status, n)
        weights *= np.where((status & OUTSIDE) > 0, 0.0,
                            np.where(((status & FALLBACK) > 0) & ((status & PROJECTED) == 0), fallback_weight, 1.0))
    return weights


def graph_laplacian(faces: ArrayLike, vertex_count: int) -> scipy.sparse.csr_matrix:
    """(n, n) uniform graph Laplacian ``L = D - A`` of the mesh edges (symmetric, positive semi-definite)."""
    faces = as_faces(faces, vertex_count=vertex_count)
    adjacency = geometry.vertex_adjacency(faces, vertex_count)
    loops = adjacency.diagonal()
    if loops.any():   # a degenerate face's (i, i) "edge" is no edge
        adjacency = (adjacency - scipy.sparse.diags(loops)).tocsr()
        adjacency.eliminate_zeros()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return (scipy.sparse.diags(degree) - adjacency).tocsr()


class HarmonicFill:
    """Harmonic (Laplace) fill of per-vertex values on a mesh; one factorisation per unknown mask.

    Parameters
    ----------
    faces : (m, 3) int
        The shared registered topology.
    vertex_count : int
        n, the number of vertices (``faces.max() + 1`` if None).
    """

    def __init__(self, faces: ArrayLike, vertex_count: int | None = None):
        faces = np.asarray(faces, dtype=np.int64)
        n = int(faces.max()) + 1 if vertex_count is None else int(vertex_count)
        self.vertex_count = n
        self.laplacian = graph_laplacian(faces, n)
        self._cache: dict[bytes, tuple] = {}

    def _factor(self, unknown: NDArray[np.bool_]):
        key = np.packbits(unknown).tobytes()
        if key not in self._cache:
            index = np.flatnonzero(unknown)
            block = self.laplacian[index][:, index]
            coupling = self.laplacian[index][:, ~unknown].tocsr()
            # Groups of unknown vertices with no known neighbour make the block singular: they
            # stay at zero and leave the system.
            count, labels = scipy.sparse.csgraph.connected_components(block, directed=False)
            touches = np.bincount(labels, weights=np.abs(coupling).sum(axis=1).A1, minlength=count) > 0
            index = index[touches[labels]]
            keep = touches[labels]
            block = block[keep][:, keep].tocsc()
            coupling = coupling[keep]
            solve = scipy.sparse.linalg.factorized(block) if len(index) else None
            if len(self._cache) > 64:    # one mask per expression is typical; keep memory bounded
                self._cache.clear()
            self._cache[key] = (index, coupling, solve)
        return self._cache[key]

    def fill(self, values: ArrayLike, known: ArrayLike) -> NDArray[np.float64]:
        """Values (n, d) or (n,) with the entries where `known` is False replaced harmonically.

        Solves ``L_uu x_u = -L_uk x_k`` (the unknowns' rows of ``L x = 0``) with the known values
        fixed: each unknown value is the mean of its neighbours'.
        """
        values = np.asarray(values, dtype=np.float64)
        flat = values.reshape(self.vertex_count, -1)
        known = np.asarray(known, dtype=bool)
        if known.shape != (self.vertex_count,):
            raise ValueError(f"known must have shape ({self.vertex_count},), got {known.shape}")
        out = flat.copy()
        unknown = ~known
        if not unknown.any():
            return out.reshape(values.shape)
        if not known.any():
            out[:] = 0.0
            return out.reshape(values.shape)
        index, coupling, solve = self._factor(unknown)
        out[unknown] = 0.0
        if solve is not None:
            rhs = -(coupling @ flat[known])
            out[index] = np.column_stack([solve(rhs[:, c]) for c in range(rhs.shape[1])])
        return out.reshape(values.shape)


def fill_unreliable(displacements: ArrayLike, faces: ArrayLike, reliable: ArrayLike | Sequence | None, *,
                    filler: HarmonicFill | None = None) -> NDArray[np.float64]:
    """(k, n, 3) displacements with every expression's unreliable vertices filled harmonically.

    Parameters
    ----------
    displacements : (k, n, 3) or (n, 3) float
        ``M^k``, mm.
    faces : (m, 3) int
        Shared topology.
    reliable : (k, n) or (n,) bool, or None
        True where expression k's displacement is a measurement (:func:`reliable_vertices` of the
        neutral's and the expression's status). None: returned unchanged.
    filler : HarmonicFill, optional
        Reuse its factorisations (one per distinct mask).
    """
    displacements = np.asarray(displacements, dtype=np.float64)
    stack = displacements.reshape(-1, displacements.shape[-2], 3)
    if reliable is None:
        return displacements.copy()
    reliable = np.asarray(reliable, dtype=bool)
    if reliable.ndim == 1:
        reliable = np.broadcast_to(reliable, stack.shape[:2])
    if reliable.shape != stack.shape[:2]:
        raise ValueError(f"reliable must have shape {stack.shape[:2]}, got {reliable.shape}")
    filler = filler or HarmonicFill(faces, stack.shape[1])
    out = np.stack([filler.fill(d, mask) for d, mask in zip(stack, reliable)]) if len(stack) else stack.copy()
    return out.reshape(displacements.shape)


__all__ = ["FALLBACK_WEIGHT", "HarmonicFill", "fill_unreliable", "graph_laplacian", "reliable_vertices",
           "vertex_weights"]
