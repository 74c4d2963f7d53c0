"""ModelNet40 (`modelnet40_ply_hdf5_2048`) and the two registration protocols built on it.

Protocol "rpmnet" (RPM-Net / Predator, ModelNet and ModelLoNet; spec 1.2 B): categories 0-19
train/val, 20-39 test; each cloud cropped by a plane through its centroid with a direction
uniform on S^2 keeping p_keep of the points; the source rotated by Euler x, y, z in [0, 45 deg]
(R = Rx Ry Rz) and translated U[-0.5, 0.5]^3; both resampled to 717 points; Gaussian jitter
sigma 0.01 clipped to 0.05; shuffled. Protocol "geotransformer" (spec 1.2 A): 32 asymmetric
categories, unit-sphere normalisation, zyx Euler angles, crop keeps the 0.7 N points farthest
along a (phi, theta) plane normal through the origin, 717 points. Evaluation samples are fixed:
sample i uses seed i (`SetDeterministic`); training draws from the pipeline's generator.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Sequence

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from psreg_jax.transforms import apply_transform_np

ASYMMETRIC_EXCLUDED = (5, 6, 9, 10, 15, 19, 34, 37)  # bottle bowl cone cup flower_pot lamp tent vase


POSES = ("modelnet45", "so3")


def draw_rotation(protocol: "ModelNetProtocol", rng: np.random.Generator, order: str) -> np.ndarray:
    """[3, 3]: Euler angles uniform in [0, rotation_deg] (`order`: the protocol's convention), or
    uniform on SO(3) for pose so3."""
    if protocol.pose == "so3":
        return Rotation.random(random_state=rng).as_matrix()
    ang = rng.uniform(size=3) * np.deg2rad(protocol.rotation_deg)
    if order == "xyz":
        return (Rotation.from_euler("x", ang[0]).as_matrix() @ Rotation.from_euler("y", ang[1]).as_matrix()
                @ Rotation.from_euler("z", ang[2]).as_matrix())
    return Rotation.from_euler(order, ang).as_matrix()


@dataclasses.dataclass(frozen=True)
class ModelNetProtocol:
    """One registration protocol; defaults are RPM-Net/Predator's ModelNet (p_keep 0.7)."""

    name: str = "rpmnet"  # rpmnet | geotransformer
    p_keep: tuple[float, float] = (0.7, 0.7)  # (src, ref); ModelLoNet: (0.5, 0.5)
    # when set, each pair draws one keep ratio for both clouds from these (training mixes), else p_keep
    p_keep_choices: tuple[float, ...] = ()
    num_points: int = 717
    rotation_deg: float = 45.0
    # modelnet45: the source turned by Euler angles of at most rotation_deg (the papers' protocol);
    # so3: a rotation uniform on SO(3) (any pose)
    pose: str = "modelnet45"
    translation: float = 0.5
    noise_sigma: float = 0.01
    noise_clip: float = 0.05

    def __post_init__(self):
        if self.name not in ("rpmnet", "geotransformer"):
            raise ValueError(f"unknown ModelNet protocol {self.name!r} (rpmnet | geotransformer)")
        if self.pose not in POSES:
            raise ValueError(f"unknown pose {self.pose!r} ({' | '.join(POSES)})")
        if not all(0.0 < p <= 1.0 for p in (*self.p_keep, *self.p_keep_choices)):
            raise ValueError(f"p_keep must lie in (0, 1], got {self.p_keep} / choices {self.p_keep_choices}")

    def draw_p_keep(self, rng: np.random.Generator) -> tuple[float, float]:
        """(src, ref) keep ratios of one pair."""
        if not self.p_keep_choices:
            return tuple(self.p_keep)
        k = float(self.p_keep_choices[rng.integers(len(self.p_keep_choices))])
        return k, k


def read_modelnet_h5(files: Sequence[str | pathlib.Path]) -> dict[str, np.ndarray]:
    """Concatenate `data` [M, 2048, 3], `normal` and `label` [M] of ModelNet HDF5 files."""
    out: dict[str, list] = {"points": [], "normals": [], "labels": []}
    for f in files:
        f = pathlib.Path(f)
        if not f.is_file():
            raise FileNotFoundError(f"ModelNet HDF5 file not found: {f}")
        try:
            with h5py.File(f, "r") as h:
                pts = np.asarray(h["data"], np.float32)
                out["points"].append(pts)
                out["normals"].append(np.asarray(h["normal"], np.float32) if "normal" in h else np.zeros_like(pts))
                out["labels"].append(np.asarray(h["label"]).reshape(-1).astype(np.int64))
        except (OSError, KeyError) as e:
            raise ValueError(f"{f}: not a ModelNet HDF5 file with data/label ({e})") from None
        if pts.ndim != 3 or pts.shape[-1] != 3:
            raise ValueError(f"{f}: data has shape {pts.shape}, expected [M, N, 3]")
    if not out["points"]:
        raise ValueError("no ModelNet HDF5 files given")
    return {k: np.concatenate(v) for k, v in out.items()}


def _listed_files(root: pathlib.Path, listing: str) -> list[pathlib.Path]:
    path = root / listing
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (expected the modelnet40_ply_hdf5_2048 folder with "
                                f"train_files.txt / test_files.txt)")
    # the listing holds paths like data/modelnet40_ply_hdf5_2048/ply_data_train0.h5
    return [root / pathlib.Path(line.strip()).name for line in path.read_text().splitlines() if line.strip()]


def uniform_2_sphere(rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on S^2 (RPM-Net's sampler)."""
    phi = rng.uniform(0.0, 2 * np.pi)
    cos_theta = rng.uniform(-1.0, 1.0)
    theta = np.arccos(cos_theta)
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), cos_theta])


def crop_rpmnet(points: np.ndarray, p_keep: float, rng: np.random.Generator) -> np.ndarray:
    """Keep the points above the (1 - p_keep) percentile of the signed distance to a random plane
    through the centroid (p_keep 0.5: the strictly positive half-space). Returns a row mask."""
    if p_keep >= 1.0:
        return np.ones(len(points), bool)
    normal = uniform_2_sphere(rng)
    dist = (points - points.mean(0)) @ normal
    if p_keep == 0.5:
        return dist > 0
    return dist > np.percentile(dist, (1.0 - p_keep) * 100)


def crop_geotransformer(points: np.ndarray, keep_ratio: float, rng: np.random.Generator) -> np.ndarray:
    """Keep the round(keep_ratio N) points farthest along a plane normal (phi U[0,2pi), theta U[0,pi))."""
    phi, theta = rng.uniform(0, 2 * np.pi), rng.uniform(0, np.pi)
    normal = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    k = int(round(keep_ratio * len(points)))
    mask = np.zeros(len(points), bool)
    mask[np.argsort(-(points @ normal))[:k]] = True
    return mask


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n rows without repetition, or all rows plus random repeats if there are fewer."""
    m = len(points)
    if m == 0:
        raise ValueError("cannot resample an empty cloud")
    if m >= n:
        return points[rng.choice(m, n, replace=False)]
    return points[np.concatenate([np.arange(m), rng.choice(m, n - m, replace=True)])]


def jitter(points: np.ndarray, sigma: float, clip: float, rng: np.random.Generator) -> np.ndarray:
    return points + np.clip(sigma * rng.standard_normal(points.shape), -clip, clip)


def _rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, t
    return out


def make_pair(raw: np.ndarray, protocol: ModelNetProtocol, rng: np.random.Generator) -> dict[str, Any]:
    """One registration sample from a clean shape [N, 3]: ref, src, transform (src -> ref)."""
    raw = np.asarray(raw, np.float64)
    p_keep = protocol.draw_p_keep(rng)
    if protocol.name == "rpmnet":
        ref = raw[crop_rpmnet(raw, p_keep[1], rng)]
        src = raw[crop_rpmnet(raw, p_keep[0], rng)]
        r = draw_rotation(protocol, rng, "xyz")
        t = rng.uniform(-protocol.translation, protocol.translation, 3)
        src = apply_transform_np(src, _rigid(r, t))
        gt = np.linalg.inv(_rigid(r, t))  # source -> reference
    else:
        raw = raw - raw.mean(0)
        raw = raw / np.linalg.norm(raw, axis=1).max()
        r = draw_rotation(protocol, rng, "zyx")
        t = rng.uniform(-protocol.translation, protocol.translation, 3)
        gt = _rigid(r, t)  # T maps src -> ref; src = T^-1 raw
        src_full = (raw - t) @ r
        ref = raw[crop_geotransformer(raw, p_keep[1], rng)]
        src = src_full[crop_geotransformer(src_full, p_keep[0], rng)]
    ref = resample(ref, protocol.num_points, rng)
    src = resample(src, protocol.num_points, rng)
    ref = jitter(ref, protocol.noise_sigma, protocol.noise_clip, rng)
    src = jitter(src, protocol.noise_sigma, protocol.noise_clip, rng)
    ref, src = ref[rng.permutation(len(ref))], src[rng.permutation(len(src))]
    return {"ref_points": ref, "src_points": src, "transform": gt, "raw_points": raw}


class ShapePairs:
    """Random-access registration pairs over clean shapes under a ModelNet protocol.

    `ds[i]` is deterministic (seed i, as `SetDeterministic`); `ds.sample(i, rng)` draws a fresh
    crop/transform per call (training, fed the pipeline's per-element generator).
    """

    def __init__(self, points: np.ndarray, labels: np.ndarray, protocol: ModelNetProtocol,
                 names: Sequence[str] | None = None, deterministic: bool = True):
        if len(points) == 0:
            raise ValueError("no shapes in this split")
        self.points, self.labels, self.protocol = points, labels, protocol
        self.names = list(names) if names is not None else [f"shape_{i}" for i in range(len(points))]
        self.deterministic = deterministic

    def __len__(self) -> int:
        return len(self.points)

    def sample(self, index: int, rng: np.random.Generator | None = None) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} shapes")
        if self.deterministic or rng is None:
            rng = np.random.default_rng(index)
        out = make_pair(self.points[index], self.protocol, rng)
        return {**out, "index": int(index), "label": int(self.labels[index]), "scene": self.names[index]}

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.sample(index)


def modelnet_pairs(root: str | pathlib.Path, split: str, protocol: ModelNetProtocol = ModelNetProtocol(),
                   deterministic: bool | None = None, val_fraction: float = 0.2, seed: int = 0) -> ShapePairs:
    """ModelNet40 registration pairs for split train | val | test under `protocol`.

    root: the `modelnet40_ply_hdf5_2048` folder. rpmnet: train = official train files, categories
    0-19; val = official test files, categories 0-19; test = official test files, categories 20-39.
    geotransformer: asymmetric categories; train/val a seeded 80/20 split of the official train
    files (the reference's split is unseeded), test = official test files.
    """
    root = pathlib.Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"ModelNet root not found: {root} (expected modelnet40_ply_hdf5_2048)")
    if split not in ("train", "val", "test"):
        raise ValueError(f"unknown ModelNet split {split!r} (train | val | test)")
    listing = "train_files.txt" if (split == "train" or (split == "val" and protocol.name == "geotransformer")) \
        else "test_files.txt"
    data = read_modelnet_h5(_listed_files(root, listing))
    labels = data["labels"]
    if protocol.name == "rpmnet":
        keep = labels < 20 if split in ("train", "val") else labels >= 20
    else:
        keep = ~np.isin(labels, ASYMMETRIC_EXCLUDED)
        if split != "test":
            idx = np.flatnonzero(keep)
            perm = np.random.default_rng(seed).permutation(len(idx))
            n_val = int(round(val_fraction * len(idx)))
            chosen = idx[perm[:n_val]] if split == "val" else idx[perm[n_val:]]
            keep = np.zeros_like(keep)
            keep[np.sort(chosen)] = True
    names_file = root / "shape_names.txt"
    classes = names_file.read_text().split() if names_file.is_file() else None
    names = [classes[l] if classes else str(l) for l in labels[keep]]
    det = (split != "train") if deterministic is None else deterministic
    return ShapePairs(data["points"][keep], labels[keep], protocol, names, deterministic=det)
