"""Synthetic 3DMatch-like fragment pairs (room corner with boxes), for tests and benchmarks.

Not a dataset for accuracy claims: it exists so tests and benchmarks run on structured clouds of a
chosen size without downloads. Fragments are voxelised at `voxel_size` keeping one point per voxel,
like the 3DMatch fragments.
"""

from __future__ import annotations

import numpy as np


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation [3, 3] (QR of a Gaussian matrix)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _sample_rect(rng, origin, u, v, n):
    a, b = rng.random((2, n, 1))
    return origin + a * u + b * v


def _box_faces(centre, size, yaw):
    """Five visible faces (no bottom) of a yawed box as (origin, u, v) rectangles."""
    c, s = np.cos(yaw), np.sin(yaw)
    ex = np.array([c, s, 0.0]) * size[0]
    ey = np.array([-s, c, 0.0]) * size[1]
    ez = np.array([0.0, 0.0, size[2]])
    o = centre - ex / 2 - ey / 2
    return [
        (o + ez, ex, ey),
        (o, ex, ez),
        (o + ey, ex, ez),
        (o, ey, ez),
        (o + ex, ey, ez),
    ]


def room_scene(num_points: int, seed: int = 0, voxel_size: float = 0.025) -> np.ndarray:
    """A room corner (floor, two walls) with boxes, about `num_points` points after voxelisation."""
    rng = np.random.default_rng(seed)
    target_area = num_points * voxel_size**2 * 0.55
    # floor L^2 + two walls of height 0.6 L + boxes (~0.35 L^2) ~= 2.55 L^2
    side = float(np.sqrt(target_area / 2.55))
    height = 0.6 * side
    box_scale = min(1.0, side / 4.0)
    rects = [
        (np.zeros(3), np.array([side, 0, 0]), np.array([0, side, 0])),
        (np.zeros(3), np.array([side, 0, 0]), np.array([0, 0, height])),
        (np.zeros(3), np.array([0, side, 0]), np.array([0, 0, height])),
    ]
    num_boxes = max(3, int(side**2 / 2))
    for _ in range(num_boxes):
        size = rng.uniform([0.3, 0.3, 0.3], [1.0, 1.0, 1.2]) * box_scale
        centre = np.array([*rng.uniform(0.15 * side, 0.85 * side, size=2), 0.0])
        rects += _box_faces(centre, size, rng.uniform(0, np.pi))
    areas = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v in rects])
    dense = 6 * target_area / voxel_size**2
    parts = [
        _sample_rect(rng, o, u, v, max(1, int(dense * a / areas.sum())))
        for (o, u, v), a in zip(rects, areas)
    ]
    points = np.concatenate(parts, axis=0)
    points += rng.normal(scale=0.002, size=points.shape)
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def fragment_pair(
    num_points: int, seed: int = 0, voxel_size: float = 0.025, overlap: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ref, src, transform): two overlapping crops of one scene, src moved by a random rigid motion.

    Each fragment has about `num_points` points; `overlap` is the shared fraction of the scene
    extent along x. `transform` [4, 4] maps src onto ref (ref ~= R src + t), float64.
    """
    if not 0.0 < overlap < 1.0:
        raise ValueError(f"overlap must be in (0, 1), got {overlap}")
    share = 1.0 / (2.0 - overlap)  # fraction of the scene in each fragment
    scene = room_scene(int(num_points / share), seed=seed, voxel_size=voxel_size)
    x = scene[:, 0]
    lo, hi = np.quantile(x, [share, 1.0 - share])
    ref = scene[x <= lo]
    src_world = scene[x >= hi]
    rng = np.random.default_rng(seed + 1)
    rotation = random_rotation(rng)
    translation = rng.uniform(-1.0, 1.0, size=3)
    src = (src_world - translation) @ rotation  # src = R^T (p - t)
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return ref.astype(np.float64), src.astype(np.float64), transform


class SyntheticPairs:
    """Generated room-corner pairs (tests, demos, benchmarks); pair i is fixed by its seed."""

    def __init__(self, num_pairs: int, points: int = 1500, seed: int = 0, overlap: float = 0.5):
        self.num_pairs, self.points, self.seed, self.overlap = num_pairs, points, seed, overlap

    def __len__(self):
        return self.num_pairs

    def __getitem__(self, i):
        ref, src, t = fragment_pair(self.points, seed=self.seed * 100003 + int(i), overlap=self.overlap)
        return {"ref_points": ref, "src_points": src, "transform": t, "index": int(i)}
