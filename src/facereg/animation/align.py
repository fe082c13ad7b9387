"""Rigid alignment of registered expressions to their neutral on the parts an expression moves least.

Scans of one person's expressions are never taken in the same head pose, so before the displacements
M^k = V_k - V_0 of paper section IV are taken, every registered expression V_k is moved rigidly onto
its neutral V_0. The fit uses the vertices an expression moves least (forehead, nose bridge, upper
head): a per-vertex prior weight (the *stable mask*) times robust IRLS weights on the residuals
(Tukey's biweight or Huber), so the parts that do move (mouth, cheeks, brows) cannot drag the head.

All arrays share one registered topology: row i of every (n, 3) array is the same facial point (mm).
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg._validate import as_points
from facereg.geometry import similarity_align, transform_points

#: Median of the length of a 3D standard normal vector (chi distribution, 3 dof): turns the median
#: residual length into a per-axis noise scale, as 1.4826 x MAD does in 1D.
_MEDIAN_CHI3 = 1.5382

#: Tuning constants giving 95 % efficiency under Gaussian noise (Holland & Welsch 1977).
TUKEY_C = 4.685
HUBER_K = 1.345

#: Base-model point names (fnmatch patterns) an expression moves least: nose bridge, inner and outer
#: eye corners and any derived forehead / temple / upper-head points a base model defines. Brows
#: are left out: surprise and anger move them by centimetres.
DEFAULT_STABLE_POINTS = ("nose_bridge_*", "eye_right_0", "eye_right_3", "eye_left_0", "eye_left_3",
                         "forehead*", "temple*", "head*", "upper_head*")


class RigidFit(NamedTuple):
    """A robust rigid fit of an expression onto its neutral."""

    matrix: NDArray[np.float64]       # (4, 4) maps expression points into the neutral's frame
    rotation: NDArray[np.float64]     # (3, 3)
    translation: NDArray[np.float64]  # (3,) mm
    weights: NDArray[np.float64]      # (n,) final weight per vertex: prior x robust, in [0, 1]
    rms_mm: float                     # weighted RMS residual of the final fit
    iterations: int


class AlignedExpressions(NamedTuple):
    """Expressions moved into their neutral's frame by :func:`align_expressions`."""

    vertices: NDArray[np.float64]     # (k, n, 3) mm, in the neutral's frame
    fits: list[RigidFit]              # one per expression
    mask: NDArray[np.float64]         # (n,) prior weight used (the stable region)


def _prior_weights(mask: ArrayLike | None, n: int) -> NDArray[np.float64]:
    if mask is None:
        return np.ones(n)
    prior = np.asarray(mask, dtype=np.float64).ravel()
    if prior.shape != (n,):
        raise ValueError(f"mask must have shape ({n},), got {np.shape(mask)}")
    if not np.isfinite(prior).all() or (prior < 0).any():
        raise ValueError("mask weights must be finite and non-negative")
    if np.count_nonzero(prior) < 3:
        raise ValueError("mask must select at least 3 vertices")
    return prior


def robust_weights(residual_mm: NDArray, scale_mm: float, *, estimator: str = "tukey") -> NDArray[np.float64]:
    """IRLS weight of each residual length for a noise scale (Tukey biweight or Huber).

    Tukey: ``(1 - (r / (c s))^2)^2`` for ``r < c s``, else 0, ``c = 4.685``; Huber: 1 for
    ``r <= k s``, else ``k s / r``, ``k = 1.345``.
    """
    if estimator == "tukey":
        u = residual_mm / (TUKEY_C * scale_mm)
        return np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
    if estimator == "huber":
        bound = HUBER_K * scale_mm
        return np.where(residual_mm <= bound, 1.0, bound / np.maximum(residual_mm, 1e-300))
    raise ValueError(f"estimator must be 'tukey' or 'huber', got {estimator!r}")


def robust_rigid_fit(source: ArrayLike, target: ArrayLike, *, mask: ArrayLike | None = None,
                     estimator: str = "tukey", min_scale_mm: float = 0.05, max_iterations: int = 50,
                     tolerance_mm: float = 1e-7) -> RigidFit:
    """Rigid transform taking `source` onto `target`, robust to the vertices that moved (IRLS).

    Each iteration fits a weighted rigid transform (Umeyama 1991, via
    :func:`facereg.geometry.similarity_align` without scale), measures the residual length r_i of
    every vertex, estimates the noise scale ``s = median(r) / 1.5382`` over the vertices with a
    positive prior (the median length of a 3D Gaussian vector is 1.5382 sigma), floors it at
    `min_scale_mm`, and sets the weights to ``prior_i x psi(r_i / s)``.

    Parameters
    ----------
    source : (n, 3) float
        Points to move (a registered expression), mm.
    target : (n, 3) float
        The same points in the reference pose (its neutral), mm.
    mask : (n,) bool or float, optional
        Prior weight per vertex (the stable region); all ones if None.
    estimator : {"tukey", "huber"}
        Tukey's biweight gives moving vertices weight 0 (redescending); Huber only down-weights them.
    min_scale_mm : float
        Floor of the noise scale, so noise-free data does not shrink the inlier band to nothing.
    max_iterations, tolerance_mm
        Stop when no vertex moves by more than `tolerance_mm` between iterations.
    """
    source = as_points(source, name="source")
    target = as_points(target, name="target", count=len(source))
    prior = _prior_weights(mask, len(source))
    inside = prior > 0
    weights = prior.copy()
    fit = similarity_align(source, target, weights=weights, allow_scale=False)
    moved = transform_points(source, fit.matrix)
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        residual = np.linalg.norm(target - moved, axis=1)
        scale = max(float(np.median(residual[inside])) / _MEDIAN_CHI3, min_scale_mm)
        candidate = prior * robust_weights(residual, scale, estimator=estimator)
        if np.count_nonzero(candidate) < 3:   # everything rejected: keep the last usable weights
            break
        weights = candidate
        fit = similarity_align(source, target, weights=weights, allow_scale=False)
        new_moved = transform_points(source, fit.matrix)
        change = float(np.abs(new_moved[inside] - moved[inside]).max())
        moved = new_moved
        if change < tolerance_mm:
            break
    return RigidFit(fit.matrix, fit.rotation, fit.translation, weights, fit.rms_mm, iteration)


def stable_vertex_mask(neutral: ArrayLike, expressions: ArrayLike, *, fraction: float = 0.35,
                       estimator: str = "tukey", weights: ArrayLike | None = None) -> NDArray[np.bool_]:
    """Default stable region from vertex motion statistics: the vertices expressions move least.

    Every expression is first fitted robustly onto the neutral with all vertices as candidates;
    a vertex's motion is its largest residual over the expressions, and the `fraction` of vertices
    with the smallest motion form the mask. With a single expression this is the robust fit's own
    inlier set, ranked.

    Parameters
    ----------
    neutral : (n, 3) float
    expressions : (k, n, 3) float
        Registered expressions in any head pose, mm.
    fraction : float in (0, 1]
        Share of vertices kept.
    weights : (k, n) or (n,) float, optional
        Reliability weight of each vertex in each expression (:func:`~facereg.animation.reliability.vertex_weights`):
        the fits use them, and a vertex with weight 0 in any expression is never stable.

    Returns
    -------
    (n,) bool
    """
    neutral = as_points(neutral, name="neutral")
    expressions = _as_stack(expressions, len(neutral), name="expressions")
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    per_expression = _expression_weights(weights, expressions.shape[:2])
    motion = np.zeros(len(neutral))
    for expression, w in zip(expressions, per_expression):
        fit = robust_rigid_fit(expression, neutral, estimator=estimator, mask=w)
        residual = np.linalg.norm(neutral - transform_points(expression, fit.matrix), axis=1)
        motion = np.maximum(motion, np.where(w > 0, residual, np.inf) if w is not None else residual)
    keep = max(3, int(round(fraction * len(neutral))))
    keep = max(3, min(keep, int(np.isfinite(motion).sum())))
    mask = np.zeros(len(neutral), dtype=bool)
    mask[np.argsort(motion, kind="stable")[:keep]] = True
    return mask


def _expression_weights(weights: ArrayLike | None, shape: tuple[int, int]) -> list:
    """Per-expression (n,) weights (or Nones) from None, (n,) or (k, n)."""
    if weights is None:
        return [None] * shape[0]
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 1:
        weights = np.broadcast_to(weights, shape)
    if weights.shape != shape:
        raise ValueError(f"weights must have shape {shape} or ({shape[1]},), got {weights.shape}")
    return list(weights)


def stable_mask_from_base(point_names: Sequence[str], base_triangles: ArrayLike, vertex_parent_face: ArrayLike,
                          *, stable_points: Sequence[str] = DEFAULT_STABLE_POINTS) -> NDArray[np.bool_]:
    """Stable region from base-model regions: fine vertices inside coarse triangles of stable points.

    A registered vertex is stable when all three corners of its coarse (base-model) parent
    triangle are named by one of the `stable_points` patterns (nose bridge, eye corners and any
    forehead / temple points the base defines).

    Parameters
    ----------
    point_names : sequence of str
        Name of each base-model point (e.g. iBUG names ``nose_bridge_0``).
    base_triangles : (t, 3) int
        Coarse triangles over the base points.
    vertex_parent_face : (n,) int
        Coarse triangle containing each registered vertex (``Topology.vertex_parent_face``).
    stable_points : sequence of str
        fnmatch patterns of stable point names.

    Returns
    -------
    (n,) bool
    """
    names = list(point_names)
    stable_point = np.array([any(fnmatch.fnmatchcase(name, pattern) for pattern in stable_points)
                             for name in names], dtype=bool)
    base_triangles = np.asarray(base_triangles, dtype=np.int64)
    stable_triangle = stable_point[base_triangles].all(axis=1)
    return stable_triangle[np.asarray(vertex_parent_face, dtype=np.int64)]


def align_expressions(neutral: ArrayLike, expressions: ArrayLike, *, mask: ArrayLike | None = None,
                      estimator: str = "tukey", fraction: float = 0.35, min_scale_mm: float = 0.05,
                      weights: ArrayLike | None = None) -> AlignedExpressions:
    """Move every registered expression rigidly onto its neutral, robustly, on the stable region.

    Parameters
    ----------
    neutral : (n, 3) float
        The person's registered neutral, mm.
    expressions : (k, n, 3) float
        The same person's registered expressions, each in its own head pose.
    mask : (n,) bool or float, optional
        Prior weight per vertex (1 on forehead, nose bridge, upper head). Default:
        :func:`stable_vertex_mask` with `fraction`.
    estimator : {"tukey", "huber"}
        Robust weight function on the residuals (see :func:`robust_rigid_fit`).
    weights : (k, n) or (n,) float, optional
        Reliability of each vertex in each expression, multiplying the prior (0 for vertices off
        the scan, lower for fallback ones: :func:`~facereg.animation.reliability.vertex_weights`).

    Returns
    -------
    AlignedExpressions
        Aligned vertices (k, n, 3) in the neutral's frame, the fits and the mask used.
    """
    neutral = as_points(neutral, name="neutral")
    expressions = _as_stack(expressions, len(neutral), name="expressions")
    per_expression = _expression_weights(weights, expressions.shape[:2])
    if mask is None:
        prior = stable_vertex_mask(neutral, expressions, fraction=fraction, estimator=estimator,
                                   weights=weights).astype(np.float64)
    else:
        prior = _prior_weights(mask, len(neutral))
    fits = [robust_rigid_fit(expression, neutral, mask=prior if w is None else prior * w, estimator=estimator,
                             min_scale_mm=min_scale_mm)
            for expression, w in zip(expressions, per_expression)]
    aligned = np.stack([transform_points(e, f.matrix) for e, f in zip(expressions, fits)]) if fits else \
        np.zeros((0, len(neutral), 3))
    return AlignedExpressions(aligned, fits, prior)


def _as_stack(array: ArrayLike, n: int, *, name: str) -> NDArray[np.float64]:
    stack = np.ascontiguousarray(array, dtype=np.float64)
    if stack.ndim == 2:
        stack = stack[None]
    if stack.ndim != 3 or stack.shape[1:] != (n, 3):
        raise ValueError(f"{name} must have shape (k, {n}, 3), got {np.shape(array)}")
    if not np.isfinite(stack).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return stack
