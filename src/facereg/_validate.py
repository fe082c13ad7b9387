"""Shape and value checks shared by every layer (programming errors -> ValueError)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def as_points(points: ArrayLike, *, name: str = "points", count: int | None = None,
              dim: int = 3) -> NDArray[np.float64]:
    """Return `points` as a C-contiguous (n, dim) float64 array of finite values.

    Raises ``ValueError`` naming the argument when the shape is wrong or values are not finite.
    """
    array = np.ascontiguousarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != dim:
        raise ValueError(f"{name} must have shape (n, {dim}), got {array.shape}")
    if count is not None and len(array) != count:
        raise ValueError(f"{name} must have {count} rows, got {len(array)}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return array


def as_faces(faces: ArrayLike, *, vertex_count: int, name: str = "faces") -> NDArray[np.int64]:
    """Return `faces` as a C-contiguous (m, 3) int64 array indexing `vertex_count` vertices."""
    array = np.ascontiguousarray(faces, dtype=np.int64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (m, 3), got {array.shape}")
    if array.size and (array.min() < 0 or array.max() >= vertex_count):
        raise ValueError(f"{name} index out of range [0, {vertex_count})")
    return array


def frozen_copy(array: ArrayLike | None, dtype=None) -> NDArray | None:
    """A read-only C-contiguous copy of `array` (None stays None): never aliases the caller's array,
    so data derived from it once can never go stale."""
    if array is None:
        return None
    copy = np.array(array, dtype=dtype, order="C")
    copy.flags.writeable = False
    return copy
