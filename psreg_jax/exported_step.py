"""The train step serialized per input signature (jax.export), so a resumed run skips tracing it.

Tracing and lowering the full training step costs ~13 s at the demo size on this CPU (of a ~30 s
restart); a process that finds the artifact of its step deserialises it instead and compiles the
same StableHLO, which the persistent compilation cache then serves. One device, one process only
(multi-device runs keep the plain jitted step). An artifact is keyed by everything that shapes the
program: the psreg_jax source, jax/jaxlib versions, the device kind, the caller's salt (the
resolved config) and the flat input signature; any change gives a new key, never a stale program.

Layout: DIR/<key>.jaxexport (jax.export.serialize of the step over flat leaves) and
DIR/<key>.json (the metric names, so outputs are rebuilt without tracing).
"""

from __future__ import annotations

import functools
import hashlib
import json
import pathlib

import jax
import jaxlib

_PACKAGE = pathlib.Path(__file__).resolve().parent


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 over every psreg_jax source file and the jax / jaxlib versions."""
    h = hashlib.sha256(f"{jax.__version__}|{jaxlib.__version__}".encode())
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


class ExportedStep:
    """Call like the jitted step `(state, batch) -> (state, metrics)`; metrics a flat dict.

    State leaves are donated as by the jitted step."""

    def __init__(self, jitted, folder: str | pathlib.Path, salt: str):
        self.jitted, self.folder, self.salt = jitted, pathlib.Path(folder), salt
        self._entries: dict = {}
        self.loaded = 0  # artifacts deserialised (not traced) in this process

    def _key(self, treedef, leaves) -> str:
        sig = [(tuple(x.shape), str(x.dtype)) for x in leaves]
        text = json.dumps([code_fingerprint(), jax.devices()[0].device_kind, self.salt, str(treedef), sig])
        return hashlib.sha256(text.encode()).hexdigest()[:32]

    def _prepare(self, treedef, leaves, n_state: int):
        key = self._key(treedef, leaves)
        blob, names = self.folder / f"{key}.jaxexport", self.folder / f"{key}.json"
        if blob.is_file() and names.is_file():
            exported = jax.export.deserialize(bytearray(blob.read_bytes()))
            metric_names = json.loads(names.read_text())
            self.loaded += 1
        else:
            metric_names = []

            def flat_step(*flat):
                state, batch = jax.tree.unflatten(treedef, flat)
                state, metrics = self.jitted(state, batch)
                metric_names[:] = sorted(metrics)
                return (*jax.tree.leaves(state), *(metrics[k] for k in metric_names))

            specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
            exported = jax.export.export(jax.jit(flat_step))(*specs)
            self.folder.mkdir(parents=True, exist_ok=True)
            for path, data in ((names, json.dumps(metric_names).encode()), (blob, bytes(exported.serialize()))):
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_bytes(data)
                tmp.replace(path)  # the .jaxexport last: a reader that sees it also sees the names
        return jax.jit(exported.call, donate_argnums=tuple(range(n_state))), metric_names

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
