"""3DMatch / 3DLoMatch (Predator's processed fragments, used by GeoTransformer, PEAL and PSReg).

Layout under `root`:
  data/train|test/<scene>/cloud_bin_<i>.pth     fragments: torch.save of float64 (N, 3) arrays
  metadata/{train,val,3DMatch,3DLoMatch}.pkl    pairs, GeoTransformer layout (list of dicts:
                                                pcd0 = ref, pcd1 = src, rotation, translation,
                                                overlap, scene_name, frag_id0/1) or Predator
                                                layout (dict of lists: tgt = ref, src, rot, trans)
  metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/gt.log, gt.info, gt_overlap.log
The transform of a pair maps src onto ref (ref ~= R src + t).
"""

from __future__ import annotations

import pathlib
import pickle
import re
import warnings
import zlib
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.data.pth import read_pth_points

SPLITS = ("train", "val", "3DMatch", "3DLoMatch")


class PairInfo(NamedTuple):
    scene: str
    ref_path: str
    src_path: str
    ref_frame: int
    src_frame: int
    transform: np.ndarray  # [4, 4] src -> ref
    overlap: float


def _frame(path: str) -> int:
    m = re.search(r"cloud_bin_(\d+)", path)
    return int(m.group(1)) if m else -1


def _transform(rot, trans) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = np.asarray(rot, np.float64).reshape(3, 3)
    t[:3, 3] = np.asarray(trans, np.float64).reshape(3)
    return t


class _Restricted(pickle.Unpickler):
    def find_class(self, module, name):
        if module.startswith("numpy"):
            module = module.replace("numpy.core", "numpy._core", 1) if module.startswith("numpy.core") else module
            return super().find_class(module, name)
        if module == "_codecs" and name == "encode":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to unpickle {module}.{name} in metadata")


def load_metadata(path: str | pathlib.Path) -> list[PairInfo]:
    """Pairs of a metadata .pkl in either layout (format detected from its keys)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"3DMatch metadata not found: {path}")
    with open(path, "rb") as f:
        try:
            meta = _Restricted(f).load()
        except Exception as exc:  # noqa: BLE001
            raise ValueError(f"{path}: unreadable metadata pickle ({exc})") from exc
    pairs = []
    if isinstance(meta, list):  # GeoTransformer
        for k, m in enumerate(meta):
            missing = {"pcd0", "pcd1", "rotation", "translation"} - set(m)
            if missing:
                raise ValueError(f"{path}: entry {k} lacks {sorted(missing)}")
            scene = m.get("scene_name") or pathlib.PurePosixPath(m["pcd0"]).parent.name
            pairs.append(PairInfo(scene, m["pcd0"], m["pcd1"], int(m.get("frag_id0", _frame(m["pcd0"]))),
                                  int(m.get("frag_id1", _frame(m["pcd1"]))),
                                  _transform(m["rotation"], m["translation"]), float(m.get("overlap", np.nan))))
    elif isinstance(meta, dict) and {"src", "tgt", "rot", "trans"} <= set(meta):  # Predator
        for k in range(len(meta["src"])):
            ref, src = str(meta["tgt"][k]), str(meta["src"][k])
            pairs.append(PairInfo(pathlib.PurePosixPath(ref).parent.name, ref, src, _frame(ref), _frame(src),
                                  _transform(meta["rot"][k], meta["trans"][k]),
                                  float(meta["overlap"][k]) if "overlap" in meta else float("nan")))
    else:
        raise ValueError(f"{path}: neither GeoTransformer (list of dicts) nor Predator (src/tgt/rot/trans) metadata")
    return pairs


def read_npy_points(path: pathlib.Path) -> np.ndarray:
    """A fragment stored as an [N, 3] .npy array (the packaged real-scan fragments)."""
    try:
        points = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: corrupt .npy fragment ({e})") from None
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"{path}: expected a non-empty [N, 3] array, got shape {points.shape}")
    return points.astype(np.float64)


class ThreeDMatchPairs:
    """Random-access 3DMatch pairs: `ds[i]` -> dict(ref_points, src_points, transform, scene, ...).

    skip_corrupt: a corrupt or empty fragment is skipped (the next pair is returned) with a counted
    warning instead of raising.
    point_limit: in training (`train=True`) a cloud with more points is randomly subsampled to it
    (GeoTransformer: 30000); at test all points are kept.
    crop_radius: in training, each cloud is first cut to a ball of this radius (metres) around a
    point of its own (`crop_to_own_balls`); None = whole fragments. Outside training a pair is
    always the two whole fragments: nothing an evaluation reads depends on the ground truth.
    """

    def __init__(self, root: str | pathlib.Path, split: str, point_limit: int | None = 30000,
                 train: bool | None = None, metadata: str | pathlib.Path | None = None,
                 skip_corrupt: bool = False, crop_radius: float | None = None,
                 overlap_radius: float = 0.05):
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"3DMatch root not found: {self.root} (expected data/ and metadata/ inside)")
        if split not in SPLITS and metadata is None:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS} or an explicit metadata file")
        self.split = split
        self.train = (split == "train") if train is None else train
        self.point_limit = point_limit
        self.crop_radius, self.overlap_radius = crop_radius, overlap_radius
        self.skip_corrupt, self.skipped = skip_corrupt, 0
        self.pairs = load_metadata(metadata or self.root / "metadata" / f"{split}.pkl")

    def __len__(self) -> int:
        return len(self.pairs)

    def resolve(self, rel: str) -> pathlib.Path:
        """A metadata path -> the fragment file (GeoTransformer paths are relative to data/)."""
        sub = "train" if self.split in ("train", "val") else "test"
        for cand in (self.root / "data" / rel, self.root / "data" / sub / rel, self.root / rel):
            if cand.is_file():
                return cand
        raise FileNotFoundError(f"fragment {rel!r} not found under {self.root / 'data'}")

    def missing_fragments(self) -> list[str]:
        """Metadata paths whose fragment file does not exist (checked up front, not mid-epoch)."""
        missing = []
        for p in sorted({q for pair in self.pairs for q in (pair.ref_path, pair.src_path)}):
            try:
                self.resolve(p)
            except FileNotFoundError:
                missing.append(p)
        return missing

    def load_points(self, rel: str, rng: np.random.Generator | None, limit: bool = True) -> np.ndarray:
        path = self.resolve(rel)
        points = read_npy_points(path) if path.suffix == ".npy" else read_pth_points(path)
        return self.limit_points(points, rel, rng) if limit else points

    def limit_points(self, points: np.ndarray, rel: str, rng: np.random.Generator | None) -> np.ndarray:
        if self.train and self.point_limit is not None and points.shape[0] > self.point_limit:
            rng = rng or np.random.default_rng(zlib.crc32(rel.encode()))  # deterministic without a generator
            points = points[rng.permutation(points.shape[0])[: self.point_limit]]
        return points

    def sample(self, index: int, rng: np.random.Generator | None = None) -> dict[str, Any]:
        return self.__getitem__(index, rng)

    def __getitem__(self, index: int, rng: np.random.Generator | None = None) -> dict[str, Any]:
        if not 0 <= index < len(self.pairs):
            raise IndexError(f"pair {index} out of range for {len(self.pairs)} pairs")
        if not self.skip_corrupt:
            return self._load(index, rng)
        for k in range(len(self.pairs)):  # the next readable pair, deterministically
            try:
                return self._load((index + k) % len(self.pairs), rng)
            except ValueError as e:
                self.skipped += 1
                warnings.warn(f"skipping corrupt pair {(index + k) % len(self.pairs)} ({e}); "
                              f"{self.skipped} skipped so far", stacklevel=2)
        raise ValueError(f"every pair of {self.root} is unreadable")

    def _load(self, index: int, rng: np.random.Generator | None) -> dict[str, Any]:
        p = self.pairs[index]
        if self.train and self.crop_radius is not None:
            ref, src = self.load_points(p.ref_path, rng, limit=False), self.load_points(p.src_path, rng, limit=False)
            crop_rng = rng or np.random.default_rng(zlib.crc32(f"{p.ref_path} {p.src_path}".encode()))
            try:
                ref, src = crop_to_own_balls(ref, src, p.transform, self.crop_radius, crop_rng, self.overlap_radius)
            except ValueError as e:
                raise ValueError(f"pair {index} ({p.ref_path}, {p.src_path}): {e}") from None
            ref, src = self.limit_points(ref, p.ref_path, rng), self.limit_points(src, p.src_path, rng)
        else:
            ref, src = self.load_points(p.ref_path, rng), self.load_points(p.src_path, rng)
        return {
            "ref_points": ref, "src_points": src,
            "transform": p.transform.copy(), "scene": p.scene, "ref_frame": p.ref_frame,
            "src_frame": p.src_frame, "overlap": p.overlap, "index": index,
        }


def crop_to_own_balls(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, radius: float,
                      rng: np.random.Generator, overlap_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Training crops: ref [N, 3], src [M, 3] (transform [4, 4]: src -> ref) each cut to a ball of
    `radius` around a centre of its own. The reference centre is a reference point drawn among those
    with a source point within `overlap_radius`; the source centre is a source point of the overlap
    drawn within `radius` of it (in the common frame), so the crops overlap but their centres and
    borders do not coincide (co-centred crops teach the model that the two centres match). Points
    stay in their own frames."""
    src_in_ref = src @ transform[:3, :3].T + transform[:3, 3]
    dist, _ = cKDTree(src_in_ref).query(ref, distance_upper_bound=overlap_radius)
    overlapping = np.flatnonzero(np.isfinite(dist))
    if overlapping.size == 0:
        raise ValueError(f"no overlap to crop around: no reference point has a source point within "
                         f"{overlap_radius:g} under the ground-truth transform")
    ref_centre = ref[rng.choice(overlapping)]
    d_src, _ = cKDTree(ref).query(src_in_ref, distance_upper_bound=overlap_radius)
    near = np.isfinite(d_src) & (np.linalg.norm(src_in_ref - ref_centre, axis=1) <= radius)
    candidates = np.flatnonzero(near)
    src_centre = src_in_ref[rng.choice(candidates)] if candidates.size else ref_centre
    keep_ref = np.linalg.norm(ref - ref_centre, axis=1) <= radius
    keep_src = np.linalg.norm(src_in_ref - src_centre, axis=1) <= radius
    return ref[keep_ref], src[keep_src]
