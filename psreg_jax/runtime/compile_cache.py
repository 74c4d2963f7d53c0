"""The persistent XLA compilation cache, on by default for train, evaluate and register.

A restarted run (or a second `register` call in a new process) loads its compiled programs from
disk instead of recompiling (tens of seconds per shape on a CPU). Where it lives:

  setting "auto" (default): $PSREG_COMPILE_CACHE if set, else JAX's own JAX_COMPILATION_CACHE_DIR
                            if set, else <psreg cache>/xla (~/.cache/psreg_jax/xla or $PSREG_CACHE/xla)
  "off" or "":              no persistent cache
  any other string:         that folder

`CacheStats` counts hits and misses of this process (jax.monitoring events), so a run can say
whether it compiled or loaded; `CompileTimer` sums the seconds XLA spent compiling (or loading
from this cache) while it is open, so a time budget can leave compiles out
(`train.max_seconds_excludes_compile`, the ablation's per-row budgets).

`default_xla_flags()` (called first by `train` and `demo`) turns XLA:CPU's YNNPACK library
fusions off: their thunks load slowly from the cache (the demo train step: 11.4 s to deserialize
with them, 7.5 s without; a restart's first step 19.6 -> 13.7 s). The price, measured here with a
niced training beside it: +4-5 s per fresh compile and, on the GeoTransformer 5k step, a few per
cent (2095-2142 ms with, 2147-2380 without; demo step 705 / 670 ms); inference at 5k points was
~10 % slower without, so evaluate / register keep XLA's default. PSREG_XLA_FLAGS=off leaves
$XLA_FLAGS alone; a flag already in $XLA_FLAGS wins.

JAX is imported inside the functions: the entry points call `default_xla_flags()` before JAX
starts its backend.
"""

from __future__ import annotations

import os
import pathlib
import threading

from psreg_jax.runtime.cache_dir import default_cache_dir

# XLA:CPU flags of our entry points (flag name, value)
ENTRY_POINT_XLA_FLAGS = (("--xla_cpu_experimental_ynn_fusion_type", ""),)

PREWARM_THREAD = "psreg-step-prewarm"  # thread-name prefix of exported_step.StepPrewarmer
_HITS = "/jax/compilation_cache/cache_hits"
_MISSES = "/jax/compilation_cache/cache_misses"


class CacheStats:
    """Persistent-cache hits / misses seen by this process since it started counting."""

    hits = 0
    misses = 0
    _listening = False

    @classmethod
    def listen(cls) -> None:
        if cls._listening:
            return
        import jax.monitoring

        def on_event(name, **_):
            if name == _HITS:
                cls.hits += 1
            elif name == _MISSES:
                cls.misses += 1

        jax.monitoring.register_event_listener(on_event)
        cls._listening = True


class CompileTimer:
    """Seconds of XLA backend compiles (a persistent-cache load included) in this process while
    open (`with CompileTimer() as t: ...; t.seconds`), except the step prewarmer's. Compiles in other
    processes (grain workers) are not seen; tracing and lowering are not counted (a few seconds per program)."""

    def __init__(self):
        self.seconds = 0.0

    def _listen(self, event: str, duration: float, **_) -> None:
        from jax._src.dispatch import BACKEND_COMPILE_EVENT

        # the step prewarmer loads programs while steps run: only the time a step waits for it
        # (ExportedStep.prewarm_wait_seconds) holds the run up
        if event == BACKEND_COMPILE_EVENT and not threading.current_thread().name.startswith(PREWARM_THREAD):
            self.seconds += duration

    def __enter__(self) -> "CompileTimer":
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc) -> None:
        import jax

        jax.monitoring.unregister_event_duration_listener(self._listen)


def default_xla_flags() -> str:
    """Add ENTRY_POINT_XLA_FLAGS to $XLA_FLAGS (not those it sets already); returns the new value.
    Effective only before JAX creates its CPU backend, so entry points call it first."""
    current = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("PSREG_XLA_FLAGS", "").strip().lower() in ("off", "0", "false", "none"):
        return current
    given = {part.split("=", 1)[0] for part in current.split()}
    extra = [f"{name}={value}" for name, value in ENTRY_POINT_XLA_FLAGS if name not in given]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
    return os.environ.get("XLA_FLAGS", "")


def resolve_cache_dir(setting: str | None = "auto") -> pathlib.Path | None:
    if setting is None or setting.strip().lower() in ("", "off", "none", "false"):
        return None
    if setting != "auto":
        return pathlib.Path(setting).expanduser()
    env = os.environ.get("PSREG_COMPILE_CACHE")
    if env is not None and env != "auto":
        return resolve_cache_dir(env)
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"])

    return default_cache_dir() / "xla"


def enable_compile_cache(setting: str | None = "auto") -> pathlib.Path | None:
    """Point JAX's persistent compilation cache at the resolved folder (None: turn it off).
    Entries are kept for any program that took more than 0.5 s to compile."""
    import jax

    CacheStats.listen()
    path = resolve_cache_dir(setting)
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
