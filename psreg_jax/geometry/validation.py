"""Input checks shared by the geometry builders: clear errors instead of deep tracebacks."""

from __future__ import annotations

import numpy as np


def check_cloud(points, name: str = "points") -> np.ndarray:
    """Validate an (N, 3) floating cloud and return it as a C-contiguous float64 array.

    Raises ValueError naming the problem: wrong type/shape/dtype, empty cloud, non-finite values.
    """
    if not isinstance(points, np.ndarray):
        try:
            points = np.asarray(points)
        except Exception as exc:  # noqa: BLE001 - anything unconvertible is a bad input
            raise ValueError(f"{name}: cannot convert {type(points).__name__} to an array") from exc
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"{name}: expected a floating dtype (float32/float64), got {points.dtype}")
    if points.shape[0] == 0:
        raise ValueError(f"{name}: the cloud is empty (0 points)")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"{name}: {bad.size} point(s) have non-finite coordinates (NaN/Inf), first at row {bad[0]}"
        )
    return np.ascontiguousarray(points, dtype=np.float64)


def check_positive(value: float, name: str) -> float:
    """Reject non-positive or non-finite scalars (voxel sizes, radii)."""
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v
