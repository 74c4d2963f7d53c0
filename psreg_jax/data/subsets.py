"""Seeded, scene-stratified pair subsets: which `n` pairs of a split a short evaluation, a baseline
sweep or the trainer's validation reads.

Evenly spaced indices alias with the way metadata files are ordered (by scene, then by fragment
pair), so two sizes of the same split can pick systematically different kinds of pair. Here each
scene's pairs are shuffled with a seeded generator and placed at evenly spaced positions in [0, 1)
with a random offset (systematic sampling per scene); the first `n` positions over all scenes are
the subset. Every scene gets its share of `n` to within one pair, the draw is the same on every run,
and a larger subset holds every pair of a smaller one.
"""

from __future__ import annotations

import zlib

import numpy as np


def pair_scenes(source) -> list[str]:
    """The scene name of every pair of `source` (one shared name when the source has none)."""
    pairs = getattr(source, "pairs", None)
    if pairs is not None and len(pairs) == len(source) and all(hasattr(p, "scene") for p in pairs):
        return [str(p.scene) for p in pairs]
    return [""] * len(source)


def pair_frames(source) -> tuple[list[int], list[int]]:
    """The (reference, source) fragment numbers of every pair of `source` (-1 where unknown)."""
    pairs = getattr(source, "pairs", None)
    if pairs is not None and len(pairs) == len(source) and all(hasattr(p, "ref_frame") for p in pairs):
        return [int(p.ref_frame) for p in pairs], [int(p.src_frame) for p in pairs]
    return [-1] * len(source), [-1] * len(source)


def pair_subset(source, n: int | None, seed: int = 0) -> np.ndarray:
    """Sorted indices of `n` pairs of `source` drawn per scene (all of them when n is None or >= len).

    source: anything with `len`; a `.pairs` list whose items have `.scene` stratifies by scene.
    """
    total = len(source)
    if n is None or n >= total:
        return np.arange(total)
    if n < 0:
        raise ValueError(f"a pair subset needs n >= 0, got {n}")
    scenes = np.asarray(pair_scenes(source))
    position = np.empty(total)
    for name in np.unique(scenes):
        members = np.flatnonzero(scenes == name)
        rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
        rank = np.empty(len(members))
        rank[rng.permutation(len(members))] = np.arange(len(members))
        position[members] = (rank + rng.random()) / len(members)
    # ties between scenes are broken by the index, so the order is total and reproducible
    order = np.lexsort((np.arange(total), position))
    return np.sort(order[:n])
