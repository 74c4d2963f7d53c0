"""A caching malloc for the entry points: XLA:CPU's per-execution buffers without page faults.

XLA:CPU allocates each execution's temporary buffer (~0.8 GB for the GeoTransformer 3DMatch step at
5k points, ~0.4 GB for the demo step) with malloc and frees it after the step. glibc serves
allocations that large with mmap and returns them with munmap, so the kernel faults in and zeroes
every page again on the next step: ~200k minor faults and ~0.8-1 s of system time per 5k step on a
2-core machine. mimalloc (the `cmeel-mimalloc` wheel, a dependency on Linux) with
`MIMALLOC_PURGE_DELAY=-1` keeps freed memory mapped, so the buffer is reused as is.

The allocator cannot be swapped inside a running process, so `use_caching_malloc()` re-executes the
entry point once with `LD_PRELOAD` set (before JAX is imported). Off switch:
`PSREG_ALLOCATOR=system`. For your own scripts and notebooks, start Python with the environment
that `python -m psreg_jax.runtime.allocator` prints (`eval "$(python -m psreg_jax.runtime.allocator)"`).
Cost: freed memory is not returned to the OS, so the process keeps its peak resident size.
"""

from __future__ import annotations

import os
import pathlib
import sys
from importlib import metadata

OFF_VALUES = ("system", "off", "0", "false", "none", "glibc")
REEXEC_MARK = "PSREG_ALLOCATOR_REEXEC"


def library_path() -> pathlib.Path | None:
    """The mimalloc shared library of the installed `cmeel-mimalloc` wheel (None where absent)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        files = metadata.files("cmeel-mimalloc") or []
    except Exception:  # not installed
        return None
    candidates = sorted(
        (f for f in files if f.name.startswith("libmimalloc.so")), key=lambda f: len(str(f))
    )
    for f in reversed(candidates):  # the versioned name (libmimalloc.so.3) is the real file
        path = pathlib.Path(f.locate()).resolve()
        if path.is_file():
            return path
    return None


def preload_environment(env: dict | None = None) -> dict | None:
    """The variables to add to `env` (default os.environ) for mimalloc, or None if off/absent."""
    env = os.environ if env is None else env
    if env.get("PSREG_ALLOCATOR", "mimalloc").strip().lower() in OFF_VALUES:
        return None
    lib = library_path()
    if lib is None:
        return None
    preload = [p for p in env.get("LD_PRELOAD", "").split(":") if p]
    extra = {} if str(lib) in preload else {"LD_PRELOAD": ":".join([str(lib), *preload])}
    if "MIMALLOC_PURGE_DELAY" not in env:
        extra["MIMALLOC_PURGE_DELAY"] = "-1"  # never return freed pages: the next step reuses them
    return extra


def active_allocator() -> str:
    """'mimalloc' when this process runs with it preloaded, else 'system'."""
    try:
        maps = pathlib.Path("/proc/self/maps").read_text()
    except OSError:
        maps = os.environ.get("LD_PRELOAD", "")
    return "mimalloc" if "libmimalloc" in maps else "system"


def process_environment(name: str, base: dict | None = None) -> dict:
    """The environment for a child process with allocator `name` ('mimalloc' or 'system')."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k != REEXEC_MARK}
    if name == "system":
        env["LD_PRELOAD"] = ":".join(p for p in env.get("LD_PRELOAD", "").split(":") if p and "mimalloc" not in p)
        env["PSREG_ALLOCATOR"] = "system"
        return env
    if name != "mimalloc":
        raise ValueError(f"allocator must be 'mimalloc' or 'system', got {name!r}")
    extra = preload_environment({**env, "PSREG_ALLOCATOR": "mimalloc"})
    if extra is None:
        raise RuntimeError("the mimalloc allocator needs the cmeel-mimalloc wheel (pip install -e .)")
    return {**env, **extra}


MISSING = ("psreg_jax: mimalloc not found (the cmeel-mimalloc wheel: pip install -e .); using the system malloc, "
           "training steps may be slower; PSREG_ALLOCATOR=system silences this")


def missing_message(env: dict | None = None) -> str | None:
    """The one line to print when mimalloc is wanted (not switched off) on Linux but not installed."""
    env = os.environ if env is None else env
    if not sys.platform.startswith("linux") or env.get("PSREG_ALLOCATOR", "mimalloc").strip().lower() in OFF_VALUES:
        return None
    return MISSING if library_path() is None else None


def use_caching_malloc() -> None:
    """Re-execute this process once with mimalloc preloaded (a no-op when it already is or when
    `PSREG_ALLOCATOR=system`; one line on stderr where the library is missing). Call before
    importing jax."""
    if os.environ.get(REEXEC_MARK):
        return
    extra = preload_environment()
    if not extra:
        message = missing_message()
        if message:
            print(message, file=sys.stderr, flush=True)
        return
    env = {**os.environ, **extra, REEXEC_MARK: "1"}
    argv = [sys.executable, *getattr(sys, "orig_argv", [sys.executable, *sys.argv])[1:]]
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, argv, env)
    except OSError as err:  # keep running with the system allocator
        print(f"psreg_jax: could not re-execute with mimalloc ({err}); using the system malloc",
              file=sys.stderr)


def main() -> int:
    extra = preload_environment()
    if extra is None:  # nothing to export: switched off (silently), or missing (one line)
        message = missing_message()
        if message:
            print(message, file=sys.stderr)
        return 1 if message else 0
    for name in ("LD_PRELOAD", "MIMALLOC_PURGE_DELAY"):
        print(f"export {name}={extra.get(name, os.environ.get(name))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
