"""Radius neighbours with the shadow index, and the reference's neighbour-limit calibration."""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
from tqdm.auto import tqdm

from psreg_jax.geometry._grid_search import RadiusGrid
from psreg_jax.geometry.grid import grid_subsample
from psreg_jax.geometry.validation import check_cloud, check_positive


def radius_neighbors(
    queries: np.ndarray,
    supports: np.ndarray | None,
    radius: float,
    limit: int,
    grid: RadiusGrid | None = None,
) -> np.ndarray:
    """The `limit` nearest supports within `radius` of every query, sorted by distance.

    Missing slots hold the shadow index N = len(supports), as in the reference. Distances are
    float32 and the bound is strict (`d < radius`), like the reference's nanoflann search on
    float32 points.

    Args:
      queries: [M, 3] query points.
      supports: [N, 3] support points (may be None when `grid` is given).
      radius: search radius > 0.
      limit: number of columns K >= 1.
      grid: optional prebuilt `RadiusGrid(supports, radius)`, reused across tables.

    Returns:
      [M, K] int32 indices into the supports; shadow index N where fewer than K neighbours exist.
    """
    radius = check_positive(radius, "radius")
    if int(limit) < 1:
        raise ValueError(f"neighbour limit must be >= 1, got {limit}")
    if grid is None:
        grid = RadiusGrid(check_cloud(supports, "supports"), radius)
    elif grid.radius != radius:
        raise ValueError(f"grid was built for radius {grid.radius}, not {radius}")
    return grid.query(queries, int(limit))


def histogram_size(voxel_size: float, radius: float) -> int:
    """Upper bound on a neighbourhood's size, ceil(4/3 pi (r / v + 1)^3) (= 180 for 3DMatch)."""
    return int(math.ceil(4.0 / 3.0 * math.pi * (radius / voxel_size + 1.0) ** 3))


def calibrate_neighbor_limits(
    samples: Iterable[Sequence[np.ndarray]],
    num_stages: int,
    init_voxel_size: float,
    init_radius: float,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    progress: bool = True,
) -> list[int]:
    """Per-stage neighbour limits as `calibrate_neighbors_stack_mode` computes them.

    Each sample is a sequence of clouds (a (ref, src) pair, or a single cloud). For every stage the
    neighbourhood sizes (within r_s, capped at the histogram size h) are histogrammed until every
    stage has more than `sample_threshold` entries; limit_s = number of bins whose cumulative count
    is < keep_ratio * total (the keep_ratio-quantile of the sizes).

    Deviation from the reference (GeoTransformer issue #52): there, neighbourhoods of size exactly h
    fall outside the histogram, so clouds where every point has >= h neighbours give a limit of 0.
    Here they are counted in the last bin, and every limit is at least 1. A stage that never
    received a sample raises ValueError.
    """
    init_voxel_size = check_positive(init_voxel_size, "init_voxel_size")
    init_radius = check_positive(init_radius, "init_radius")
    if not 0.0 < keep_ratio <= 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    hist_n = histogram_size(init_voxel_size, init_radius)
    hists = np.zeros((num_stages, hist_n + 1), dtype=np.int64)
    iterator = samples
    if progress:
        iterator = tqdm(samples, desc="calibrating neighbour limits", unit="sample", leave=False)
    for sample in iterator:
        clouds = [sample] if isinstance(sample, np.ndarray) else list(sample)
        for cloud in clouds:
            points = check_cloud(cloud)
            voxel, radius = init_voxel_size, init_radius
            for s in range(num_stages):
                if s > 0:
                    voxel *= 2.0
                    points = grid_subsample(points, voxel).astype(np.float64)
                table = radius_neighbors(points, points, radius, hist_n)
                counts = np.sum(table < points.shape[0], axis=1)
                hists[s] += np.bincount(counts, minlength=hist_n + 1)
                radius *= 2.0
        if hists.sum(axis=1).min() > sample_threshold:
            break
    totals = hists.sum(axis=1)
    if np.any(totals == 0):
        empty = [s for s in range(num_stages) if totals[s] == 0]
        raise ValueError(f"neighbour-limit calibration got no samples for stage(s) {empty}")
    cum = np.cumsum(hists, axis=1)
    limits = np.sum(cum < keep_ratio * totals[:, None], axis=1)
    return [max(int(v), 1) for v in limits]
