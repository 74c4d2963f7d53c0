"""Point-to-node partition: fine points to their nearest superpoint, and each superpoint's patch."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree


class Partition(NamedTuple):
    """Patches of one cloud (unpadded). Nf fine points, Nc nodes, K points per patch.

    point_to_node: [Nf] int32, nearest node of every fine point.
    node_masks: [Nc] bool, True where at least one fine point is assigned.
    node_knn_indices: [Nc, K] int32 into the fine points, by increasing distance; shadow Nf.
    node_knn_masks: [Nc, K] bool, True for real patch points.
    """

    point_to_node: np.ndarray
    node_masks: np.ndarray
    node_knn_indices: np.ndarray
    node_knn_masks: np.ndarray


def point_to_node_partition(points: np.ndarray, nodes: np.ndarray, patch_size: int) -> Partition:
    """Voronoi partition of `points` [Nf, 3] over `nodes` [Nc, 3] with patches of `patch_size`.

    Matches GeoTransformer's `point_to_node_partition`: each point goes to its nearest node; a
    node's patch is the `patch_size` nearest points *among those assigned to it*.
    """
    if patch_size < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    points = np.asarray(points, dtype=np.float64)
    nodes = np.asarray(nodes, dtype=np.float64)
    num_points, num_nodes = points.shape[0], nodes.shape[0]
    dist, point_to_node = cKDTree(nodes).query(points, k=1, workers=-1)
    point_to_node = point_to_node.astype(np.int64)
    node_masks = np.bincount(point_to_node, minlength=num_nodes) > 0

    order = np.lexsort((dist, point_to_node))  # by node, then by distance to it
    sorted_nodes = point_to_node[order]
    group_start = np.searchsorted(sorted_nodes, np.arange(num_nodes), side="left")
    rank = np.arange(num_points) - group_start[sorted_nodes]
    keep = rank < patch_size
    knn = np.full((num_nodes, patch_size), num_points, dtype=np.int32)
    knn[sorted_nodes[keep], rank[keep]] = order[keep]
    return Partition(
        point_to_node=point_to_node.astype(np.int32),
        node_masks=node_masks,
        node_knn_indices=knn,
        node_knn_masks=knn < num_points,
    )
