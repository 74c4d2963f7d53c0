"""NumPy/SciPy geometry that runs in the input pipeline, outside `jit`.

Grid subsampling, radius neighbours with a shadow index, the per-stage pyramid of a pair,
padding to static bucket sizes, and the point-to-node partition.
"""

from psreg_jax.geometry.grid import grid_subsample
from psreg_jax.geometry.neighbors import calibrate_neighbor_limits, radius_neighbors
from psreg_jax.geometry.partition import point_to_node_partition
from psreg_jax.geometry.pyramid import (
    BucketRule,
    CloudPyramid,
    PairPyramid,
    PyramidConfig,
    build_cloud_pyramid,
    build_pair_pyramid,
    collate_pairs,
    pad_pair,
)
from psreg_jax.geometry.validation import check_cloud

__all__ = [
    "BucketRule",
    "CloudPyramid",
    "PairPyramid",
    "PyramidConfig",
    "build_cloud_pyramid",
    "build_pair_pyramid",
    "calibrate_neighbor_limits",
    "check_cloud",
    "collate_pairs",
    "grid_subsample",
    "pad_pair",
    "point_to_node_partition",
    "radius_neighbors",
]
