"""Voxel-grid subsampling with the reference semantics (GeoTransformer's C++ extension).

The voxel origin is floor(min / v) * v and each output point is the barycentre of the input points
falling in its voxel. Output order is by voxel key (the reference's order is a hash-map iteration
order and implementation-defined; nothing downstream depends on it).
"""

from __future__ import annotations

import numpy as np

from psreg_jax.geometry.validation import check_cloud, check_positive


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates [N, 3] (int64) relative to the origin floor(min / v) * v."""
    origin = np.floor(points.min(axis=0) / voxel_size) * voxel_size
    return np.floor((points - origin) / voxel_size).astype(np.int64)


def grid_subsample(points, voxel_size: float, return_inverse: bool = False):
    """Barycentres of the occupied voxels.

    Args:
      points: [N, 3] floating array.
      voxel_size: voxel edge length v > 0.
      return_inverse: also return, for every input point, the index of its output voxel.

    Returns:
      [M, 3] float32 barycentres (and [N] int64 inverse indices when asked).
    """
    points = check_cloud(points)
    voxel_size = check_positive(voxel_size, "voxel_size")
    keys = voxel_keys(points, voxel_size)
    # One scalar key per voxel: the grid extent is bounded by the cloud, so this cannot overflow
    # for any cloud whose extent / voxel_size < 2**21 per axis.
    extent = keys.max(axis=0) + 1
    if np.any(extent >= 2**21):
        raise ValueError(
            f"voxel_size {voxel_size} is too small for a cloud of extent "
            f"{np.ptp(points, axis=0)} (more than 2**21 voxels per axis)"
        )
    flat = (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack(
        [np.bincount(inverse, weights=points[:, c], minlength=counts.size) for c in range(3)], axis=1
    )
    centres = (sums / counts[:, None]).astype(np.float32)
    if return_inverse:
        return centres, inverse.astype(np.int64)
    return centres

