"""Training pairs drawn from several datasets at set shares: `MixedPairs`.

`data.train_mix = ("packaged_scans:0.3",)` makes 30 % of every training epoch come from the
packaged scans' training split and the rest from `data.dataset`'s. The epoch is laid out once:
the main source's pairs, then each extra source's pairs repeated (cyclically) until it fills its
share, so the source stays random-access and the pipeline's shuffle mixes them. A repeated pair
draws a new crop and new point subset each time it is read (`sample(i, rng)`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class MixedPairs:
    """One epoch of `main`'s pairs plus each extra source's pairs at its share of the epoch.

    main: a random-access pair source; extras: [(source, share)], 0 < share, sum(shares) < 1.
    `ds[i]` / `ds.sample(i, rng)` read pair `i` of the layout; `parts` names where each index
    comes from; `pairs` holds each index's metadata (scene, frames) where the sources have it.
    """

    def __init__(self, main, extras: list[tuple[Any, float]]):
        if len(main) == 0:
            raise ValueError("the main training source of a mix has no pairs")
        total_share = sum(share for _, share in extras)
        if not extras or total_share >= 1.0 or any(share <= 0 for _, share in extras):
            raise ValueError(f"MixedPairs needs extra sources with shares > 0 summing below 1, got "
                             f"{[share for _, share in extras]}")
        for source, _ in extras:
            if len(source) == 0:
                raise ValueError("an extra training source of the mix has no pairs")
        self.sources = [main] + [source for source, _ in extras]
        total = math.ceil(len(main) / (1.0 - total_share))
        counts = [len(main)] + [max(1, round(total * share)) for _, share in extras]
        self._part = np.concatenate([np.full(n, k) for k, n in enumerate(counts)])
        self._index = np.concatenate([np.arange(n) % len(s) for n, s in zip(counts, self.sources)])
        self.counts = counts

    def __len__(self) -> int:
        return len(self._part)

    def locate(self, index: int) -> tuple[int, int]:
        """Layout index -> (source number, index in that source)."""
        if not 0 <= index < len(self):
            raise IndexError(f"pair {index} out of range for {len(self)} pairs")
        return int(self._part[index]), int(self._index[index])

    def distinct(self) -> list[tuple[int, int]]:
        """Every (source number, index) once: what a prior dump has to register."""
        return [(k, i) for k, s in enumerate(self.sources) for i in range(len(s))]

    @property
    def pairs(self) -> list:
        per_source = [getattr(s, "pairs", None) for s in self.sources]
        if any(p is None or len(p) != len(s) for p, s in zip(per_source, self.sources)):
            return [None] * len(self)
        return [per_source[k][i] for k, i in zip(self._part, self._index)]

    def sample(self, index: int, rng: np.random.Generator | None = None) -> dict[str, Any]:
        part, i = self.locate(index)
        source = self.sources[part]
        if rng is not None and hasattr(source, "sample"):
            return source.sample(i, rng)
        return source[i]

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.sample(index, None)
