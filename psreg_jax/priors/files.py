"""The first model's priors on disk: <root>/<scene>/<ref_frame>_<src_frame>.npz with
`estimated_transform` (the GeoTransformer / PEAL layout), `transform` (the ground truth) and `valid`.
Written by `psreg-dump-priors` (psreg_jax/cli/dump_priors.py), read by
`priors.sources.NpzPriorFile`."""

from __future__ import annotations

import os
import pathlib

import numpy as np

FORMAT_DATASETS = ("3dmatch", "packaged_scans", "rooms")  # fixed pairs with scene / frame numbers


def prior_path(root, scene: str, ref_frame: int, src_frame: int) -> pathlib.Path:
    """Where the prior of one pair lives (what `priors.sources.NpzPriorFile` reads)."""
    return pathlib.Path(root) / scene / f"{ref_frame}_{src_frame}.npz"


def write_prior(path: pathlib.Path, estimated: np.ndarray, transform: np.ndarray, valid: bool) -> None:
    """One pair's npz, written atomically (a killed dump never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, estimated_transform=np.asarray(estimated, np.float64), transform=np.asarray(transform, np.float64),
             valid=np.bool_(valid))
    os.replace(tmp, path)
