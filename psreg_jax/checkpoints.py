"""Model weights in and out: training workdirs (orbax), single-file exports, compatibility checks.

A single-file export (`.psreg`) is msgpack (flax.serialization) of
  {"format": FORMAT, "config": <the ml-collections config as JSON>, "variables": {params, constants}}
so it loads without the training workdir or the config file it came from.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import ml_collections
import numpy as np
from flax import serialization

FORMAT = "psreg-jax-export/1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or of another architecture."""


def _tree_shapes(tree) -> dict[str, tuple]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(k): tuple(np.shape(v)) for k, v in flat}


def check_compatible(variables, expected, what: str) -> None:
    """Raise CheckpointError naming the first differences between two parameter trees."""
    got, want = _tree_shapes(variables), _tree_shapes(expected)
    if got == want:
        return
    missing = sorted(set(want) - set(got))[:3]
    extra = sorted(set(got) - set(want))[:3]
    shape = [f"{k}: {got[k]} vs {want[k]}" for k in sorted(set(got) & set(want)) if got[k] != want[k]][:3]
    raise CheckpointError(f"{what} does not match this model configuration (missing {missing}, unexpected "
                          f"{extra}, shape mismatches {shape}); was it trained with another config?")


def export_params(path: str | pathlib.Path, variables, config, description: str = "") -> pathlib.Path:
    """Write params (+ constants), the config (surface ConfigDict or typed Config) and a one-line
    description to one file."""
    from psreg_jax.config import Config  # the config pulls in the model: `register --help` stays fast without it

    path = pathlib.Path(path)
    surface = config.surface() if isinstance(config, Config) else config
    payload = {"format": FORMAT, "config": surface.to_json_best_effort(), "description": description,
               "variables": jax.tree.map(np.asarray, dict(variables))}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(serialization.msgpack_serialize(payload))
    tmp.replace(path)
    return path


def _config(text: str, where) -> ml_collections.ConfigDict:
    """The surface config stored with weights, checked to translate (a clear error if it does not)."""
    from psreg_jax.checks import ConfigError
    from psreg_jax.config import config_from_json, translate  # as in export_params

    try:
        c = config_from_json(text)
        translate(c)
    except ConfigError as e:
        raise CheckpointError(f"{where}: its config does not load in this psreg-jax version ({e})") from None
    return c


def import_params(path: str | pathlib.Path, with_description: bool = False):
    """(variables, config) of a single-file export (+ its description if asked)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file not found: {path}")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # noqa: BLE001 - msgpack raises several types
        raise CheckpointError(f"{path}: not a psreg-jax export ({type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a psreg-jax export (format {payload.get('format') if isinstance(payload, dict) else None!r}, "
                              f"expected {FORMAT!r})")
    out = payload["variables"], _config(payload["config"], path)
    return (*out, payload.get("description", "")) if with_description else out


def restore_workdir(workdir: str | pathlib.Path, step: int | None = None,
                    best: bool = False) -> tuple[dict, ml_collections.ConfigDict, int]:
    """(variables, config, step) of the latest (or given) checkpoint of a training workdir;
    best=True: the best validation checkpoint (train.eval_every)."""
    import orbax.checkpoint as ocp  # ~1 s to import; only a workdir (not an export) needs it

    workdir = pathlib.Path(workdir).absolute()
    if not (workdir / "checkpoints").is_dir():
        raise CheckpointError(f"no checkpoints in {workdir} (expected {workdir / 'checkpoints'})")
    cfg_path = workdir / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"{cfg_path} missing: cannot tell which model the checkpoint holds")
    folder = workdir / ("best" if best else "checkpoints")
    if best and not folder.is_dir():
        raise CheckpointError(f"no best checkpoint in {workdir} (train with train.eval_every set)")
    with ocp.CheckpointManager(folder) as manager:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoints in {workdir / 'checkpoints'}")
        restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    state = restored["state"]
    variables = {"params": state["params"]}
    if state.get("constants"):
        variables["constants"] = state["constants"]
    return variables, _config(cfg_path.read_text(), cfg_path), int(step)


def load_model(source: str | pathlib.Path) -> tuple[dict, ml_collections.ConfigDict, dict[str, Any]]:
    """A workdir or a single-file export -> (variables, config, info)."""
    source = pathlib.Path(source)
    if source.is_dir():
        variables, config, step = restore_workdir(source)
        return variables, config, {"source": str(source), "step": step}
    variables, config, description = import_params(source, with_description=True)
    return variables, config, {"source": str(source), "description": description}
