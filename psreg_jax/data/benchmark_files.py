"""3DMatch benchmark files: gt.log / est.log (5-line blocks), gt.info (7-line blocks), gt_overlap.log.

gt.log block: "i j n" then the 4x4 transform that maps fragment j into fragment i.
gt.info block: "i j n" then the 6x6 information matrix.
"""

from __future__ import annotations

import pathlib
from typing import NamedTuple

import numpy as np


class LogEntry(NamedTuple):
    i: int
    j: int
    n: int
    matrix: np.ndarray  # [4, 4] (log) or [6, 6] (info)


def _read_blocks(path: str | pathlib.Path, rows: int) -> list[LogEntry]:
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"benchmark file not found: {path}")
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    block = rows + 1
    if len(lines) % block:
        raise ValueError(f"{path}: {len(lines)} non-empty lines is not a multiple of {block}")
    out = []
    for b in range(0, len(lines), block):
        head = lines[b]
        try:
            i, j, n = (int(float(x)) for x in head[:3])
            m = np.array([[float(x) for x in ln] for ln in lines[b + 1: b + block]])
        except ValueError as exc:
            raise ValueError(f"{path}: malformed block at line {b + 1}: {exc}") from None
        if len(head) < 3 or m.shape != (rows, rows):
            raise ValueError(f"{path}: block at line {b + 1} is not 'i j n' + a {rows}x{rows} matrix")
        out.append(LogEntry(i, j, n, m))
    return out


def read_log(path) -> list[LogEntry]:
    """gt.log / est.log entries with [4, 4] transforms."""
    return _read_blocks(path, 4)


def read_info(path) -> list[LogEntry]:
    """gt.info entries with [6, 6] information matrices."""
    return _read_blocks(path, 6)


def read_overlap(path) -> dict[tuple[int, int], float]:
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"benchmark file not found: {path}")
    out = {}
    for ln in path.read_text().splitlines():
        if ln.strip():
            i, j, o = ln.replace(",", " ").split()[:3]
            out[(int(i), int(j))] = float(o)
    return out


def _write_blocks(path, entries, rows: int) -> None:
    with open(path, "w") as f:
        for i, j, n, m in entries:
            f.write(f"{int(i)}\t{int(j)}\t{int(n)}\n")
            for row in np.asarray(m, dtype=np.float64).reshape(rows, rows):
                f.write("\t".join(f"{v:.12e}" for v in row) + "\n")


def write_log(path, entries) -> None:
    """Write (i, j, n, transform [4, 4]) entries in the gt.log format."""
    _write_blocks(path, entries, 4)


def write_info(path, entries) -> None:
    """Write (i, j, n, information [6, 6]) entries in the gt.info format."""
    _write_blocks(path, entries, 6)
