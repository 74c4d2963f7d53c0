"""Rigid transforms in NumPy (outside jit): [4, 4] matrices that map src points onto ref.
The jitted counterpart is `psreg_jax.model.registration.apply_transform`."""

from __future__ import annotations

import numpy as np


def apply_transform_np(points, transform) -> np.ndarray:
    """points [..., 3] moved by a [4, 4] rigid transform; keeps the points' float dtype."""
    points = np.asarray(points)
    t = np.asarray(transform, dtype=points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64)
    return points @ t[:3, :3].T + t[:3, 3]


def normalized_frame_transform(transform, centre, scale) -> np.ndarray:
    """T in input units from T_n acting on normalised points N(x) = (x - centre) * scale:
    T = N^-1 T_n N."""
    t = np.array(transform, np.float64)
    t[:3, 3] = centre - t[:3, :3] @ centre + t[:3, 3] / scale
    return t


def to_normalized_frame(transform, centre, scale) -> np.ndarray:
    """The inverse of `normalized_frame_transform`: T_n = N T N^-1."""
    t = np.array(transform, np.float64)
    t[:3, 3] = (t[:3, :3] @ centre + t[:3, 3] - centre) * scale
    return t
