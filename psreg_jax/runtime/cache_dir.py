"""Where psreg-jax keeps what it downloads, renders and compiles: $PSREG_CACHE, else
$XDG_CACHE_HOME/psreg_jax, else ~/.cache/psreg_jax."""

from __future__ import annotations

import os
import pathlib


def default_cache_dir() -> pathlib.Path:
    if os.environ.get("PSREG_CACHE"):
        return pathlib.Path(os.environ["PSREG_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "psreg_jax"
