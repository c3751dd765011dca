"""Argument checks shared by the kernels' Python wrappers.

Numba kernels assume well-formed input; these checks run first so that a wrong shape or dtype
raises a ``ValueError`` naming the argument instead of failing deep inside compiled code.
"""
from __future__ import annotations

import numpy as np


def as_points(points, name: str, *, rows: int = 3, finite: bool = False) -> np.ndarray:
    """Validate a point array and return it as C-contiguous float64 of shape (rows+, n).

    :param points: <np.float: rows+, n> (nuScenes orientation: one column per point).
    :param name: argument name used in error messages.
    :param finite: also reject NaN/Inf (use :func:`drop_nonfinite` to remove them instead).
    """
    arr = np.asarray(points)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating)
                                   or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[0] < rows:
        raise ValueError(f"{name} must have shape ({rows}+, n) with one column per point, "
                         f"got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if finite and not np.all(np.isfinite(arr[:rows])):
        raise ValueError(f"{name} contains NaN or Inf; drop them first (drop_nonfinite)")
    return arr


def drop_nonfinite(points, name: str = "points", *, rows: int = 3):
    """Remove points with a NaN/Inf coordinate.

    :return: (points <np.float64: rows+, m>, keep <np.bool: n>, n_dropped int).
    """
    arr = as_points(points, name, rows=rows)
    keep = np.all(np.isfinite(arr[:rows]), axis=0)
    n_dropped = int(keep.size - np.count_nonzero(keep))
    if n_dropped:
        arr = np.ascontiguousarray(arr[:, keep])
    return arr, keep, n_dropped


def as_mask(mask, name: str, n: int) -> np.ndarray:
    """Validate a per-point boolean mask of length n."""
    arr = np.asarray(mask)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if arr.dtype != np.bool_:
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name} must be boolean, got dtype {arr.dtype}")
        arr = arr != 0
    return np.ascontiguousarray(arr)


def as_finite_vector(value, name: str, size: int) -> np.ndarray:
    """A finite float64 vector of the given size."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return arr


def as_transform(value, name: str) -> np.ndarray:
    """A finite 4x4 float64 homogeneous transform."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite 4x4 transform, got shape {arr.shape}")
    return arr
