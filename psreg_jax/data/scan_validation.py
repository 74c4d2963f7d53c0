"""The real-scan validation split: the packaged real training scenes cut in other ways.

The packaged test scenes (and the kept-back scans users bring) are views of other sensors, cut
otherwise than the training sectors; a validation split that reuses the training cut flatters
whatever was tuned on it. Here every training scene is cut again by four families, each a "scene"
of its own in metadata/val.pkl (`val_<scene>_<family>`), fragments numbered along the family's
order so that consecutive numbers are neighbours (and are left out of the recall, as 3DMatch does):

  sectors   azimuth sectors 120 degrees wide every 40 degrees (training: 150 every 30), around
            the scene's centre, within 1.2 `window` of it (in the principal plane);
  halves    half-spaces: the points beyond a plane through the centre, the plane turned by 45
            degrees in the scene's principal plane from one fragment to the next (straight
            borders at every angle), within 1.2 `window` of the centre;
  balls     balls of `window` radius around points a third of `window` apart along the scene's
            longest axis;
  views     what a moving sensor sees: an eye walking from the scan's own station along that axis,
            `walk` per view, looking at a spot that moves along the scene; the window around the
            spot inside the eye's cone, then Open3D's hidden point removal from the eye (only the
            surfaces facing it).

Each fragment is a pass of its own (`packaged.cut_fragment`: a random 70 % of the raw points,
3 mm noise, a random rigid motion, its own 2.5 cm voxel grid); fragments under MIN_POINTS are
dropped, pairs i < j with overlap > 0.1 (fraction of j's points within 3.75 cm of i's under the
ground truth) form the split. Nothing here reads a test scene.
"""

from __future__ import annotations

import math
import pathlib
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.transforms import apply_transform_np

MIN_POINTS = 300
MAX_PAIR_OVERLAP = 0.95  # near-identical fragments (a family's cut that barely moved) tell nothing
FAMILIES = ("sectors", "halves", "balls", "views")
# scene -> (window radius in metres, sensor walk per view); the room lidar scan is 29 m long, the
# tabletop 2 m: windows of 1-2.5 m, the size of the scans the scan model registers
WINDOWS = {"room_lidar": (1.25, 0.6), "table_lms400": (0.7, 0.25)}


def principal_axes(points: np.ndarray) -> np.ndarray:
    """[3, 3] rows: the longest, middle and shortest axis of the points."""
    return np.linalg.svd(points - points.mean(0), full_matrices=False)[2]


def sector_masks(points, centre, axes, window) -> list[np.ndarray]:
    uv = (points - centre) @ axes[:2].T
    az = np.degrees(np.arctan2(uv[:, 1], uv[:, 0])) % 360.0
    near = np.linalg.norm(uv, axis=1) <= 1.2 * window
    return [near & (((az - s) % 360.0) < 120.0) for s in np.arange(0.0, 360.0, 40.0)]


def half_masks(points, centre, axes, window) -> list[np.ndarray]:
    uv = (points - centre) @ axes[:2].T
    near = np.linalg.norm(uv, axis=1) <= 1.2 * window
    out = []
    for a in np.radians(np.arange(0.0, 360.0, 45.0)):
        out.append(near & (uv @ np.array([math.cos(a), math.sin(a)]) > -0.1 * window))
    return out


def _along_axis(points, centre, axes, step, count) -> np.ndarray:
    """`count` cloud points nearest to stations `step` apart on the longest axis through the
    centre (the stations span the middle of the cloud)."""
    s = (points - centre) @ axes[0]
    lo, hi = np.quantile(s, [0.1, 0.9])
    n = int(min(count, max(2, (hi - lo) // step + 1)))
    stations = centre + np.outer(lo + step * np.arange(n) + 0.5 * ((hi - lo) - step * (n - 1)), axes[0])
    return points[cKDTree(points).query(stations)[1]]


def ball_masks(points, centre, axes, window) -> list[np.ndarray]:
    centres = _along_axis(points, centre, axes, window / 3.0, 12)
    return [np.linalg.norm(points - c, axis=1) <= window for c in centres]


def view_masks(points, centre, axes, window, walk: float, seed: int, sensor=np.zeros(3)) -> list[np.ndarray]:
    """A sensor walking from where the scan was taken (`sensor`, the PCD frame's origin for these
    single-station scans) along the longest axis, `walk` per view, looking at a spot that moves
    along the scene: each view keeps the points within `window` of the spot's distance, inside the
    cone that spans the spot's window, and visible from the eye (Open3D hidden point removal)."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    spots = _along_axis(points, centre, axes, window / 3.0, 16)
    masks = []
    for k, spot in enumerate(spots):
        eye = sensor + axes[0] * walk * (k - (len(spots) - 1) / 2.0) + rng.normal(0.0, 0.05 * window, 3)
        look = spot - eye
        reach = float(np.linalg.norm(look))
        look /= max(reach, 1e-9)
        half_angle = np.clip(np.arctan2(window, reach), np.radians(20.0), np.radians(60.0))
        rel = points - eye
        dist = np.linalg.norm(rel, axis=1)
        seen = (np.abs(dist - reach) <= window) & (rel @ look >= np.cos(half_angle) * dist)
        idx = np.flatnonzero(seen)
        mask = np.zeros(len(points), bool)
        if len(idx) >= 4:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[idx]))
            _, visible = cloud.hidden_point_removal(eye, 100.0 * float(dist[idx].max()))
            mask[idx[np.asarray(visible, np.int64)]] = True
        masks.append(mask)
    return masks


def family_masks(family: str, points, centre, window, walk, seed) -> list[np.ndarray]:
    axes = principal_axes(points)
    cut: dict[str, Callable] = {"sectors": sector_masks, "halves": half_masks, "balls": ball_masks}
    if family == "views":
        return view_masks(points, centre, axes, window, walk, seed)
    return cut[family](points, centre, axes, window)


def validation_pairs(scene: str, frags: list[np.ndarray], poses: list[np.ndarray], overlap_radius: float) -> list[dict]:
    """GeoTransformer metadata entries for the pairs of one family (fragments in the common frame)."""
    entries = []
    for i in range(len(frags)):
        tree = cKDTree(frags[i])
        for j in range(i + 1, len(frags)):
            d, _ = tree.query(frags[j], k=1, distance_upper_bound=overlap_radius)
            ov = float(np.mean(np.isfinite(d)))
            if not 0.1 < ov <= MAX_PAIR_OVERLAP:
                continue
            gt = poses[i] @ np.linalg.inv(poses[j])  # stored src frame -> stored ref frame
            entries.append({"pcd0": f"{scene}/cloud_bin_{i}.npy", "pcd1": f"{scene}/cloud_bin_{j}.npy",
                            "frag_id0": i, "frag_id1": j, "scene_name": scene, "overlap": ov,
                            "rotation": gt[:3, :3], "translation": gt[:3, 3]})
    return entries


def build_validation(scenes: dict[str, np.ndarray], out: pathlib.Path, cut_fragment, random_pose,
                     overlap_radius: float, seed: int = 7000) -> list[dict]:
    """scenes: {training scene name: raw points [N, 3] (finite)} -> fragments under
    out/data/val_<scene>_<family>/ and the metadata entries of the validation pairs."""
    entries = []
    for si, (name, xyz) in enumerate(sorted(scenes.items())):
        if name not in WINDOWS:
            raise ValueError(f"no validation windows for scene {name!r}; expected one of {sorted(WINDOWS)}")
        window, walk = WINDOWS[name]
        centre = np.median(xyz, axis=0)
        for fi, family in enumerate(FAMILIES):
            scene = f"val_{name}_{family}"
            folder = out / "data" / scene
            folder.mkdir(parents=True, exist_ok=True)
            frags, poses = [], []
            for mask in family_masks(family, xyz, centre, window, walk, seed + 100 * si + fi):
                rng = np.random.default_rng([seed, si, fi, len(frags)])
                pose = random_pose(rng)
                stored = cut_fragment(xyz[mask], pose, rng) if mask.sum() >= MIN_POINTS else np.zeros((0, 3))
                if len(stored) < MIN_POINTS:
                    continue
                np.save(folder / f"cloud_bin_{len(frags)}.npy", stored.astype(np.float32))
                frags.append(apply_transform_np(stored, np.linalg.inv(pose))), poses.append(pose)
            entries += validation_pairs(scene, frags, poses, overlap_radius)
    return entries
