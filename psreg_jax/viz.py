"""Headless pictures (matplotlib Agg, PNG): a registration before/after, coloured by cloud."""

from __future__ import annotations

import pathlib

import numpy as np

from psreg_jax.transforms import apply_transform_np

TARGET_COLOR, SOURCE_COLOR = "#1f77b4", "#ff7f0e"


def _subsample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return apply_transform_np(p, t)


def plot_registration(path: str | pathlib.Path, target: np.ndarray, source: np.ndarray, transform: np.ndarray,
                      correspondences: tuple[np.ndarray, np.ndarray] | None = None, title: str = "",
                      max_points: int = 4000, max_lines: int = 60) -> pathlib.Path:
    """Two 3D panels: the input pair and the source moved by `transform`; optional correspondence
    lines (target, source points) drawn in the 'after' panel, green within 2.5 % of the extent."""
    import matplotlib  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = pathlib.Path(path)
    tgt = _subsample(np.asarray(target), max_points)
    src = _subsample(np.asarray(source), max_points, 1)
    moved = _apply(transform, src)
    fig = plt.figure(figsize=(10, 4.8))
    lo = np.minimum(tgt.min(0), np.minimum(src.min(0), moved.min(0)))
    hi = np.maximum(tgt.max(0), np.maximum(src.max(0), moved.max(0)))
    for k, (pts, label) in enumerate(((src, "before"), (moved, "after"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(*tgt.T, s=1.5, c=TARGET_COLOR, label="target", depthshade=False)
        ax.scatter(*pts.T, s=1.5, c=SOURCE_COLOR, label="source", depthshade=False)
        if k == 1 and correspondences is not None and len(correspondences[0]):
            ref_c, src_c = correspondences
            sel = np.random.default_rng(2).permutation(len(ref_c))[:max_lines]
            moved_c = _apply(transform, np.asarray(src_c)[sel])
            tol = 0.025 * float(np.linalg.norm(hi - lo))
            for a, b in zip(np.asarray(ref_c)[sel], moved_c):
                ax.plot(*np.stack([a, b]).T, color="g" if np.linalg.norm(a - b) < tol else "r", linewidth=0.6)
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(np.maximum(hi - lo, 1e-6))
        ax.set_title(label)
        ax.set_axis_off()
        if k == 0:
            ax.legend(loc="upper left", markerscale=6, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_gallery(path: str | pathlib.Path, items: list[dict], cols: int = 3, max_points: int = 1500) -> pathlib.Path:
    """A grid of 'after' panels; items: dicts with target, source, transform, title."""
    import matplotlib  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = (len(items) + cols - 1) // cols
    fig = plt.figure(figsize=(3.4 * cols, 3.2 * rows))
    for k, it in enumerate(items):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        tgt = _subsample(np.asarray(it["target"]), max_points)
        moved = _apply(np.asarray(it["transform"]), _subsample(np.asarray(it["source"]), max_points, 1))
        ax.scatter(*tgt.T, s=1, c=TARGET_COLOR, depthshade=False)
        ax.scatter(*moved.T, s=1, c=SOURCE_COLOR, depthshade=False)
        ax.set_title(it.get("title", ""), fontsize=8)
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return pathlib.Path(path)
