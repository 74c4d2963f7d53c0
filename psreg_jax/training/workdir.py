"""A training workdir: the model signature that a resume must match, the lock that keeps a second
run out, the files written on start."""

from __future__ import annotations

import fcntl
import json
import os
import pathlib
import socket

import jax

from psreg_jax.config import Config, config_from_json, translate


class IncompatibleCheckpointError(ValueError):
    """The workdir holds a run of another configuration."""


def _model_signature(cfg: Config) -> str:
    s = cfg.surface()
    return json.dumps({"model": s.model.to_dict(), "pyramid": s.pyramid.to_dict()}, sort_keys=True, default=str)


def is_writer() -> bool:
    """Process 0 writes the workdir's files (metrics, TensorBoard, config); orbax coordinates the rest."""
    return jax.process_index() == 0


def _same_model(signature: str, cfg: Config) -> bool:
    """Whether a stored signature describes cfg's model (compared typed, so a signature written by
    an earlier version with the old duplicate geometry names still matches)."""
    if signature == _model_signature(cfg):
        return True

    try:
        old = translate(config_from_json(signature, base=cfg.surface()))
    except (ValueError, TypeError):
        return False
    return old.model.network().replace(dtype=cfg.model.dtype) == cfg.model.network() and old.bucket == cfg.bucket


class WorkdirBusyError(ValueError):
    """Another training process holds the workdir."""


class WorkdirLock:
    """An exclusive lock on WORKDIR/train.lock (flock, held while the training runs; the file holds
    the holder's pid and host). The kernel drops the lock of a process that dies, so a lock left by
    a killed run is simply taken over. Taken by process 0 of a multi-process run only."""

    def __init__(self, workdir: pathlib.Path):
        self.path, self._file = workdir / "train.lock", None

    def acquire(self) -> "WorkdirLock":
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise WorkdirBusyError(f"{self.path.parent} is in use by a running training ({holder}); wait for it, "
                                   f"stop it, or use another --workdir") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def prepare_workdir(cfg: Config, workdir) -> pathlib.Path:
    """Create the workdir, refuse one that holds another model, write config.json."""
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    sig_path = workdir / "model_signature.json"
    if sig_path.exists() and not _same_model(sig_path.read_text(), cfg):
        raise IncompatibleCheckpointError(
            f"{workdir} holds a run with another model/pyramid configuration; use a new --workdir")
    if is_writer():  # atomically: the other processes may be reading the signature right now
        for path, text in ((sig_path, _model_signature(cfg)), (workdir / "config.json",
                                                               cfg.surface().to_json_best_effort(indent=1))):
            tmp = path.with_suffix(".tmp")
            tmp.write_text(text)
            tmp.replace(path)
    return workdir
