"""metrics.jsonl and TensorBoard scalars, written by process 0."""

from __future__ import annotations

import json
import pathlib

from tensorboardX import SummaryWriter

from psreg_jax.training.workdir import is_writer


class MetricLog:
    """metrics.jsonl (train) / metrics_val.jsonl (validation) and TensorBoard scalars train/*, val/*."""

    def __init__(self, workdir: pathlib.Path, tensorboard: bool):
        self.workdir = workdir
        self.writer = None
        self.enabled = is_writer()
        if tensorboard and self.enabled:
            self.writer = SummaryWriter(str(workdir / "tensorboard"))

    def write(self, rows: list[dict], prefix: str = "train") -> None:
        if not rows or not self.enabled:
            return
        name = "metrics.jsonl" if prefix == "train" else f"metrics_{prefix}.jsonl"
        with open(self.workdir / name, "a") as f:
            for row in rows:
                f.write(json.dumps(row) + "\n")
        if self.writer is not None:
            for row in rows:
                for k, v in row.items():
                    if k != "step":
                        self.writer.add_scalar(f"{prefix}/{k}", v, row["step"])
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
