"""The train step serialized per input signature (jax.export), so a resumed run skips tracing it.

Tracing and lowering the full training step costs ~13 s at the demo size on this CPU (of a ~30 s
restart); a process that finds the artifact of its step deserialises it instead and compiles the
same StableHLO, which the persistent compilation cache then serves. One device, one process only
(multi-device runs keep the plain jitted step). An artifact is keyed by everything that shapes the
program: the psreg_jax source, jax/jaxlib versions, the device kind, the caller's salt (the
resolved config) and the flat input signature; any change gives a new key, never a stale program.

Layout: DIR/<key>.jaxexport (jax.export.serialize of the step over flat leaves) and
DIR/<key>.json ({"metrics": names, "prefix": ..., "state_leaves": n}: the metric names, so outputs
are rebuilt without tracing; older artifacts hold the bare list of names).

`StepPrewarmer` starts loading a workdir's programs on a background thread before the run has
restored its state or read its first batch: XLA:CPU's load of a cached executable (~7.5 s for the
demo step here, most of a restart) then overlaps the checkpoint restore and the input pipeline
instead of following them. It only knows an artifact's config and code (its "prefix"), not its
input shapes, so it loads every artifact of this config, the most recently used first; the step
takes a loaded program when its own key comes up, or loads it itself if the thread has not
started on it yet.
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import json
import os
import pathlib
import time
import warnings

import jax
import jaxlib

from psreg_jax import kernels
from psreg_jax.runtime.compile_cache import PREWARM_THREAD

_PACKAGE = pathlib.Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 over every psreg_jax source file and the jax / jaxlib versions."""
    h = hashlib.sha256(f"{jax.__version__}|{jaxlib.__version__}".encode())
    for path in sorted([*_PACKAGE.rglob("*.py"), *_PACKAGE.rglob("*.cc"), *_PACKAGE.rglob("*.h")]):
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def artifact_prefix(salt: str) -> str:
    """What an artifact's key shares with every input shape of one config: code, device, salt."""
    text = json.dumps([code_fingerprint(), jax.devices()[0].device_kind, salt])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def resolved_computation(model_config) -> dict:
    """What the model's computation fields resolved to in this process: the CPU kernels on or off,
    and which build of them (source, jaxlib, flags, CPU). It is part of an artifact's salt, so a
    program that calls kernels nobody registered here (a workdir resumed with PSREG_KERNELS=0, no
    compiler, another CPU) is never loaded."""
    impl = model_config.kernel_impl()
    return {"cpu_kernels": impl, "kernel_build": kernels.library_path().name if impl == "kernel" else None,
            "jaxlib": jaxlib.__version__}


def stale_reason(folder: str | pathlib.Path, salt: str, base_salt: str, computation: dict) -> str | None:
    """One line saying why the artifacts in `folder` of this code and config (`base_salt`: the salt
    without the computation) cannot serve this run, or None when one can or there are none."""
    folder, prefix, base = pathlib.Path(folder), artifact_prefix(salt), artifact_prefix(base_salt)
    others = []
    for names in sorted(folder.glob("*.json")) if folder.is_dir() else ():
        try:
            meta = _read_names(names)
        except (OSError, ValueError):
            continue
        if meta.get("prefix") == prefix:
            return None
        if meta.get("base_prefix") == base and meta.get("computation"):
            others.append(meta["computation"])
    if not others:
        return None
    before = others[-1]
    what = ", ".join(f"{k} {before.get(k)} -> {computation.get(k)}" for k in sorted(set(before) | set(computation))
                     if before.get(k) != computation.get(k))
    return f"the compiled step in {folder} was built for another computation ({what}); tracing the step again"


def _read_names(path: pathlib.Path) -> dict:
    """The sidecar json of an artifact as a dict (older ones: a bare list of metric names)."""
    data = json.loads(path.read_text())
    return {"metrics": data} if isinstance(data, list) else data


def _deserialize(blob: pathlib.Path, names: dict):
    """(jitted callable over flat leaves, metric names) of one artifact."""
    kernels.kernels_available()  # the program may call the CPU kernels: register them before compiling
    exported = jax.export.deserialize(bytearray(blob.read_bytes()))
    metric_names = names["metrics"]
    n_state = names.get("state_leaves", len(exported.out_avals) - len(metric_names))
    return exported, metric_names, n_state


def compile_exported(exported, n_state: int):
    """The compiled program of an exported step (its first n_state inputs donated). Compiled from
    its abstract inputs alone, so the step and the prewarmer build the same program and share one
    entry of the persistent compilation cache."""
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.in_avals]
    return jax.jit(exported.call, donate_argnums=tuple(range(n_state))).lower(*specs).compile()


class StepPrewarmer:
    """Compiles (in practice: loads from the persistent compilation cache) the exported steps of
    one config in `folder` on one background thread. `take(key)` -> (compiled, metric names) or
    None when that key was not found, failed, or had not started loading (then the caller loads
    it itself). `close()` drops what has not started."""

    def __init__(self, folder: str | pathlib.Path, salt: str):
        folder, prefix = pathlib.Path(folder), artifact_prefix(salt)
        found = []
        for names in folder.glob("*.json") if folder.is_dir() else ():
            blob = names.with_suffix(".jaxexport")
            try:
                meta = _read_names(names)
            except (OSError, ValueError):
                continue
            if meta.get("prefix") == prefix and blob.is_file():
                found.append((os.path.getmtime(blob), names.stem, blob, meta))
        found.sort(reverse=True)  # most recently used first (a use touches the artifact)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=PREWARM_THREAD)
        self._futures = {key: self._pool.submit(self._load, blob, meta) for _, key, blob, meta in found}

    @staticmethod
    def _load(blob: pathlib.Path, meta: dict):
        exported, metric_names, n_state = _deserialize(blob, meta)
        return compile_exported(exported, n_state), metric_names

    @property
    def keys(self) -> list[str]:
        return list(self._futures)

    def take(self, key: str):
        future = self._futures.pop(key, None)
        if future is None or future.cancel():
            return None
        try:
            return future.result()
        except Exception as e:  # noqa: BLE001 - a failed warm-up is a lost optimisation, not an error
            warnings.warn(f"loading the compiled step {key} ahead failed ({type(e).__name__}: {e}); "
                          "loading it now instead")
            return None

    def wait(self) -> None:
        """Block until every artifact has been loaded (or failed)."""
        concurrent.futures.wait(list(self._futures.values()))

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._futures = {}


class ExportedStep:
    """Call like the jitted step `(state, batch) -> (state, metrics)`; metrics a flat dict.

    State leaves are donated as by the jitted step."""

    def __init__(self, jitted, folder: str | pathlib.Path, salt: str, prewarmer: StepPrewarmer | None = None,
                 computation: dict | None = None, base_salt: str | None = None):
        self.jitted, self.folder, self.salt, self.prewarmer = jitted, pathlib.Path(folder), salt, prewarmer
        self.computation, self.base_salt = computation, base_salt
        self._entries: dict = {}
        self.loaded = 0  # artifacts deserialised (not traced) in this process
        self.prewarmed = 0  # of those, programs the prewarmer had loaded ahead
        self.prewarm_wait_seconds = 0.0  # time steps spent waiting for the prewarmer

    def _key(self, treedef, leaves) -> str:
        sig = [(tuple(x.shape), str(x.dtype)) for x in leaves]
        text = json.dumps([code_fingerprint(), jax.devices()[0].device_kind, self.salt, str(treedef), sig])
        return hashlib.sha256(text.encode()).hexdigest()[:32]

    def _prepare(self, treedef, leaves, n_state: int):
        key = self._key(treedef, leaves)
        blob, names = self.folder / f"{key}.jaxexport", self.folder / f"{key}.json"
        warm = None
        if self.prewarmer is not None:
            t0 = time.perf_counter()
            warm = self.prewarmer.take(key)
            self.prewarm_wait_seconds += time.perf_counter() - t0
        if warm is not None:
            self.loaded += 1
            self.prewarmed += 1
            _touch(blob)
            return warm
        if blob.is_file() and names.is_file():
            exported, metric_names, _ = _deserialize(blob, _read_names(names))
            self.loaded += 1
            _touch(blob)
        else:
            metric_names = []

            def flat_step(*flat):
                state, batch = jax.tree.unflatten(treedef, flat)
                state, metrics = self.jitted(state, batch)
                metric_names[:] = sorted(metrics)
                return (*jax.tree.leaves(state), *(metrics[k] for k in metric_names))

            specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
            exported = jax.export.export(jax.jit(flat_step), disabled_checks=kernels.export_checks())(*specs)
            self.folder.mkdir(parents=True, exist_ok=True)
            meta = {"metrics": metric_names, "prefix": artifact_prefix(self.salt), "state_leaves": n_state,
                    "computation": self.computation,
                    "base_prefix": artifact_prefix(self.base_salt) if self.base_salt is not None else None}
            for path, data in ((names, json.dumps(meta).encode()), (blob, bytes(exported.serialize()))):
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_bytes(data)
                tmp.replace(path)  # the .jaxexport last: a reader that sees it also sees the names
        return compile_exported(exported, n_state), metric_names

    def __call__(self, state, batch):
        state_def = jax.tree.structure(state)
        leaves, treedef = jax.tree.flatten((state, batch))
        n_state = state_def.num_leaves
        sig = (treedef, tuple((x.shape, x.dtype) for x in leaves))
        if sig not in self._entries:
            self._entries[sig] = self._prepare(treedef, leaves, n_state)
        fn, metric_names = self._entries[sig]
        out = fn(*leaves)
        return jax.tree.unflatten(state_def, out[:n_state]), dict(zip(metric_names, out[n_state:]))


def _touch(path: pathlib.Path) -> None:
    """Mark an artifact as used (the prewarmer loads the most recently used first)."""
    try:
        os.utime(path)
    except OSError:
        pass
