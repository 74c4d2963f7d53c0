"""Config -> dataset: `make_source(config, split)` for every `data.dataset` the configs name."""

from __future__ import annotations

import dataclasses
import pathlib

from psreg_jax.config import Config, DATASETS, train_mix_shares
from psreg_jax.data.mixed import MixedPairs
from psreg_jax.data.modelnet import ModelNetProtocol, modelnet_pairs
from psreg_jax.data.packaged import packaged_objects
from psreg_jax.data.synthetic import SyntheticPairs
from psreg_jax.data.threedmatch import ThreeDMatchPairs
from psreg_jax.runtime.cache_dir import default_cache_dir


def _packaged_root(c: Config, part: str) -> pathlib.Path:
    if c.data.root:
        return pathlib.Path(c.data.root)

    return default_cache_dir() / part


def scan_root(c: Config) -> pathlib.Path:
    """The 3DMatch-layout folder of a scan dataset: data.root, or the packaged / rendered default."""
    d = c.data
    if d.dataset == "3dmatch":
        return pathlib.Path(d.root)
    part, what = {"packaged_scans": ("scans", "packaged scans"), "rooms": ("rooms", "rendered rooms")}[d.dataset]
    root = _packaged_root(c, part)
    if not (root / "metadata").is_dir():
        raise FileNotFoundError(f"{what} not found in {root}; run `psreg-fetch --only {part}` "
                                f"(or set data.root)")
    return root


def protocol(c: Config, train: bool = False):
    """The ModelNet protocol of c.data (train: with the training split's keep-ratio mix)."""
    choices = tuple(c.data.train_p_keep_choices) if train else ()
    return ModelNetProtocol(name=c.data.protocol, p_keep=tuple(c.data.p_keep), p_keep_choices=choices,
                            num_points=c.data.num_points, rotation_deg=c.data.rotation_deg, pose=c.data.pose)


def make_source(c: Config, split: str | None = None, train: bool = True):
    """The random-access pair source of `c.data` for `split` (default: c.data.train_split); the
    training split with `data.train_mix` mixes the named datasets' training splits in."""
    d = c.data
    split = split or d.train_split
    if d.train_mix and split == d.train_split:
        main = make_source(dataclasses.replace(c, data=dataclasses.replace(d, train_mix=())), split, train)
        extras = [(make_source(dataclasses.replace(c, data=dataclasses.replace(d, dataset=name, root="",
                                                                                 train_mix=())), "train", train), share)
                  for name, share in train_mix_shares(d.train_mix)]
        return MixedPairs(main, extras)
    if d.dataset == "synthetic":
        seed = c.seed if train else c.seed + 1

        return SyntheticPairs(d.synthetic_pairs, d.synthetic_points, seed=seed)
    if d.dataset in ("3dmatch", "packaged_scans", "rooms"):
        root = scan_root(c)
        ds = ThreeDMatchPairs(root, split, point_limit=d.point_limit, train=train, skip_corrupt=d.skip_corrupt,
                              crop_radius=d.crop_radius, overlap_radius=d.matching_radius)
        missing = ds.missing_fragments()
        if missing:
            raise FileNotFoundError(f"{len(missing)} fragment(s) referenced by {root}/metadata/{split}.pkl are "
                                    f"missing, e.g. {missing[:3]}")
        return ds
    if d.dataset == "modelnet":
        return modelnet_pairs(d.root, split, protocol(c, train), deterministic=not train)
    if d.dataset == "packaged_objects":
        return packaged_objects(_packaged_root(c, "objects"), split, protocol(c, train), deterministic=not train)
    raise ValueError(f"data.dataset must be one of {DATASETS}, got {d.dataset!r}")
