"""Rigid helpers for registration: a face frame from landmarks and a robust similarity fit."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.errors import LandmarkFitError
from facereg.geometry import SimilarityFit, similarity_align

#: Landmarks that define the face frame (all in both schemes).
FRAME_LANDMARKS = ("eye_right_0", "eye_right_3", "eye_left_0", "eye_left_3", "nose_base_2", "nose_bridge_3")


def face_frame(landmarks) -> NDArray[np.float64]:
    """(4, 4) transform from the scan frame to a face frame (mm, no scale).

    Origin at the nose tip (``nose_bridge_3``), x from the subject's right outer eye corner to the
    left one, y up (from ``nose_base_2`` to the mean of the four eye corners, orthogonalised), z
    out of the face (toward a viewer in front). Only points that expressions hardly move are used
    (not the chin, which drops when the jaw opens).
    """
    missing = [n for n in FRAME_LANDMARKS if n not in landmarks.names]
    if missing:
        raise LandmarkFitError(f"the face frame needs landmarks {', '.join(missing)}")
    p = {n: landmarks.positions[landmarks.index(n)] for n in FRAME_LANDMARKS}
    x = p["eye_left_3"] - p["eye_right_0"]
    up = (p["eye_right_0"] + p["eye_right_3"] + p["eye_left_0"] + p["eye_left_3"]) / 4 - p["nose_base_2"]
    if np.linalg.norm(x) < 1e-9 or np.linalg.norm(up) < 1e-9:
        raise LandmarkFitError("eye corners or nose base coincide: the landmarks are degenerate")
    x = x / np.linalg.norm(x)
    up = up - x * (up @ x)
    up = up / np.linalg.norm(up)
    rotation = np.stack([x, up, np.cross(x, up)])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -rotation @ p["nose_bridge_3"]
    return matrix


def robust_similarity(source: ArrayLike, target: ArrayLike, *, allow_scale: bool = True,
                      iterations: int = 10, threshold_mm: float | None = None) -> SimilarityFit:
    """Similarity fit down-weighting outlier pairs (IRLS with Huber weights).

    Parameters
    ----------
    source, target : (n, 3) float
        Corresponding points (row i of each is the same point), mm.
    threshold_mm : float, optional
        Huber threshold; default 1.5 x the median residual of the plain fit (at least 1 mm).
    """
    fit = similarity_align(source, target, allow_scale=allow_scale)
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    for _ in range(iterations):
        residual = np.linalg.norm(target - (source @ fit.matrix[:3, :3].T + fit.matrix[:3, 3]), axis=1)
        threshold = threshold_mm if threshold_mm is not None else max(1.5 * float(np.median(residual)), 1.0)
        weights = np.where(residual <= threshold, 1.0, threshold / np.maximum(residual, 1e-12))
        fit = similarity_align(source, target, weights=weights, allow_scale=allow_scale)
    return fit
