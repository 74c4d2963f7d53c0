"""Compiled fixed-radius k-nearest search on a uniform grid (numba, parallel over queries).

Cells have the size of the search radius, so a query's neighbours lie in its 27 surrounding
cells. Distances are float32 and the bound is strict (d^2 < r^2), like the reference's nanoflann
search on float32 points; equal distances are ordered by support index.
"""

from __future__ import annotations

import os

import numba
import numpy as np

# numba tries TBB first; the TBB that pip installs beside it is often older than numba accepts, and
# then every process prints "The TBB threading layer requires TBB version 2021 update 6" before
# falling back to OpenMP. Asking for OpenMP first gives the same layer without the warning. A
# user's own NUMBA_THREADING_LAYER(_PRIORITY) wins.
if not (os.environ.get("NUMBA_THREADING_LAYER") or os.environ.get("NUMBA_THREADING_LAYER_PRIORITY")):
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@numba.njit(cache=True, nogil=True)
def _cell_keys(cells: np.ndarray, dims: np.ndarray) -> np.ndarray:
    n = cells.shape[0]
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        keys[i] = (cells[i, 0] * dims[1] + cells[i, 1]) * dims[2] + cells[i, 2]
    return keys


@numba.njit(cache=True, nogil=True, inline="always")
def _cell_candidates(cx, cy, cz, dims, sorted_keys, order):
    """Support indices in the 27 cells around cell (cx, cy, cz), sorted by index."""
    los = np.empty(27, dtype=np.int64)
    his = np.empty(27, dtype=np.int64)
    n_ranges = 0
    total = 0
    for dx in range(-1, 2):
        x = cx + dx
        if x < 0 or x >= dims[0]:
            continue
        for dy in range(-1, 2):
            y = cy + dy
            if y < 0 or y >= dims[1]:
                continue
            for dz in range(-1, 2):
                z = cz + dz
                if z < 0 or z >= dims[2]:
                    continue
                key = (x * dims[1] + y) * dims[2] + z
                lo = np.searchsorted(sorted_keys, key, side="left")
                hi = np.searchsorted(sorted_keys, key, side="right")
                if hi > lo:
                    los[n_ranges] = lo
                    his[n_ranges] = hi
                    n_ranges += 1
                    total += hi - lo
    cand = np.empty(total, dtype=np.int64)
    t = 0
    for r in range(n_ranges):
        for j in range(los[r], his[r]):
            cand[t] = order[j]
            t += 1
    cand.sort()  # ties in distance are then broken by support index
    return cand


@numba.njit(cache=True, nogil=True, inline="always")
def _nearest_in_radius(qx, qy, qz, px, py, pz, r2, dist, sel):
    """Count of candidates within the radius; their positions in `sel`, nearest first (stable)."""
    n_in = 0
    for t in range(px.shape[0]):
        ex = px[t] - qx
        ey = py[t] - qy
        ez = pz[t] - qz
        d = ex * ex + ey * ey + ez * ez
        # branch-free append: the in-radius test is unpredictable
        dist[n_in] = d
        sel[n_in] = t
        n_in += d < r2
    # insertion sort of the (few) in-radius candidates; candidates are in index order and
    # the sort is stable, so equal distances stay ordered by support index
    for a in range(1, n_in):
        d = dist[a]
        v = sel[a]
        b = a - 1
        while b >= 0 and dist[b] > d:
            dist[b + 1] = dist[b]
            sel[b + 1] = sel[b]
            b -= 1
        dist[b + 1] = d
        sel[b + 1] = v
    return n_in


@numba.njit(parallel=True, cache=True, nogil=True)
def _knn_in_radius(queries, q_order, q_cell_start, q_cell_xyz, supports, order, sorted_keys, dims,
                   r2, limit, shadow):
    """Queries are processed cell by cell: the candidates of the 27 surrounding support cells are
    gathered once per query cell, then each query keeps its `limit` nearest within the radius."""
    m = queries.shape[0]
    out = np.full((m, limit), shadow, dtype=np.int32)
    num_cells = q_cell_start.shape[0] - 1
    for c in numba.prange(num_cells):
        cand = _cell_candidates(q_cell_xyz[c, 0], q_cell_xyz[c, 1], q_cell_xyz[c, 2], dims, sorted_keys, order)
        total = cand.shape[0]
        if total == 0:
            continue
        px = np.empty(total, dtype=np.float32)
        py = np.empty(total, dtype=np.float32)
        pz = np.empty(total, dtype=np.float32)
        for t in range(total):
            px[t] = supports[cand[t], 0]
            py[t] = supports[cand[t], 1]
            pz[t] = supports[cand[t], 2]
        dist = np.empty(total, dtype=np.float32)
        sel = np.empty(total, dtype=np.int64)
        for qq in range(q_cell_start[c], q_cell_start[c + 1]):
            qi = q_order[qq]
            n_in = _nearest_in_radius(queries[qi, 0], queries[qi, 1], queries[qi, 2], px, py, pz, r2, dist, sel)
            for k in range(min(n_in, limit)):
                out[qi, k] = cand[sel[k]]
    return out


class RadiusGrid:
    """Supports [N, 3] bucketed in cells of size `radius`, ready for `query`."""

    def __init__(self, supports: np.ndarray, radius: float):
        self.supports = np.ascontiguousarray(supports, dtype=np.float32)
        self.radius = float(radius)
        self.origin = self.supports.min(axis=0).astype(np.float64)
        cells = self._cells(self.supports)
        self.dims = (cells.max(axis=0) + 1).astype(np.int64)
        keys = _cell_keys(cells, self.dims)
        self.order = np.argsort(keys, kind="stable").astype(np.int64)
        self.sorted_keys = keys[self.order]

    def _cells(self, points: np.ndarray) -> np.ndarray:
        return np.floor((points.astype(np.float64) - self.origin) / self.radius).astype(np.int64)

    def query(self, queries: np.ndarray, limit: int) -> np.ndarray:
        """[M, limit] int32 neighbour indices sorted by distance; shadow N where missing."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        q_cells = self._cells(queries)
        # Cells outside the support grid are clipped by the bounds checks in the kernel; a query
        # far outside gets an all-shadow row. Clamp to keep the int64 keys in range.
        q_cells = np.clip(q_cells, -2, self.dims + 1)
        q_keys = (q_cells[:, 0] * (self.dims[1] + 4) + q_cells[:, 1] + 2) * (self.dims[2] + 4) + (
            q_cells[:, 2] + 2
        )
        q_order = np.argsort(q_keys, kind="stable")
        sorted_q = q_keys[q_order]
        boundaries = np.flatnonzero(np.diff(sorted_q)) + 1
        q_cell_start = np.concatenate([[0], boundaries, [len(sorted_q)]]).astype(np.int64)
        q_cell_xyz = q_cells[q_order[q_cell_start[:-1]]]
        r2 = np.float32(self.radius) * np.float32(self.radius)
        return _knn_in_radius(
            queries, q_order, q_cell_start, q_cell_xyz, self.supports, self.order,
            self.sorted_keys, self.dims, r2, int(limit), np.int32(self.supports.shape[0]),
        )
