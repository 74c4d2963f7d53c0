"""What every benchmark in experiments/ shares: timing (warm-up, repeats, median / min), the
common flags (--repeats, --json, --allocator), rows printed as one JSON list or as a table, and a
measurement run in a fresh process under a chosen allocator.

    parser = bench_parser(__doc__, repeats=5, allocator=True)
    t = time_calls(lambda: compiled(variables, batch), repeats=args.repeats, warmup=1)
    rows.append({"points": n, **t.row()})                   # median_ms, min_ms
    emit(rows, args.json, [("points", ">7"), ("median_ms", ">10.1f")])
    row = in_process("bench_train:measure", config, points, allocator="mimalloc")  # a fresh process

Timings block on JAX results (`jax.block_until_ready`) when the call returns arrays.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable, Sequence

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
REPO = EXPERIMENTS.parent
ALLOCATORS = ("mimalloc", "system")


@dataclasses.dataclass
class Timing:
    """Seconds of each timed call (warm-ups left out)."""

    times_s: list[float]

    @property
    def median_ms(self) -> float:
        return statistics.median(self.times_s) * 1e3

    @property
    def min_ms(self) -> float:
        return min(self.times_s) * 1e3

    def row(self, prefix: str = "", digits: int = 1) -> dict[str, float]:
        """{prefix}median_ms and {prefix}min_ms, rounded."""
        return {f"{prefix}median_ms": round(self.median_ms, digits), f"{prefix}min_ms": round(self.min_ms, digits)}


def _block(value):
    if "jax" in sys.modules:
        import jax  # only when the benchmark itself uses JAX

        return jax.block_until_ready(value)
    return value


def time_calls(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> Timing:
    """Call `fn` `warmup` times untimed, then `repeats` times timed (each waits for its result)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        _block(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(fn())
        times.append(time.perf_counter() - t0)
    return Timing(times)


def time_alternating(variants: dict[str, Callable[[], Any]], rounds: int, repeats: int = 1,
                     warmup: int = 1) -> dict[str, Timing]:
    """Time several variants in turn, `rounds` rounds of `repeats` calls each (a warm-up call per
    variant per round), so that a noisy machine slows all of them alike."""
    times = {name: Timing([]) for name in variants}
    for _ in range(rounds):
        for name, fn in variants.items():
            times[name].times_s.extend(time_calls(fn, repeats, warmup).times_s)
    return times


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """(fn's result, seconds it took), waiting for the result."""
    t0 = time.perf_counter()
    out = _block(fn())
    return out, time.perf_counter() - t0


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def bench_parser(doc: str | None, repeats: int | None = 5, allocator: bool = False) -> argparse.ArgumentParser:
    """An ArgumentParser with --json, --repeats (unless None) and --allocator (a list: one row set each)."""
    parser = argparse.ArgumentParser(description=(doc or "").strip().splitlines()[0] if doc else None)
    parser.add_argument("--json", action="store_true", help="print one JSON list of rows")
    if repeats is not None:
        parser.add_argument("--repeats", type=int, default=repeats, help=f"timed calls per row (default {repeats})")
    if allocator:
        parser.add_argument("--allocator", nargs="+", choices=ALLOCATORS, default=["mimalloc"],
                            help="malloc of each row's process (mimalloc, as the entry points run; system: glibc's)")
    return parser


def emit(rows: list[dict], as_json: bool, columns: Sequence[tuple[str, str]] | None = None) -> None:
    """Print the rows: one JSON list (`--json`), else a table of `columns` [(key, format spec)]."""
    if as_json:
        print(json.dumps(rows))
        return
    columns = columns or [(k, "") for k in (rows[0] if rows else {})]
    cells = [[_cell(r.get(k), spec) for k, spec in columns] for r in rows]
    widths = [max([len(k)] + [len(c[i]) for c in cells]) for i, (k, _) in enumerate(columns)]
    print("  ".join(k.rjust(w) for (k, _), w in zip(columns, widths)))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths)))


def _cell(value, spec: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, (list, tuple)):
        return "+".join(str(v) for v in value)
    try:
        return format(value, spec.lstrip("<>^"))
    except (TypeError, ValueError):
        return str(value)


def in_process(target: str, *args, allocator: str = "mimalloc", env: dict | None = None, timeout: float | None = None,
               errors: str = "raise", **kwargs) -> Any:
    """Run `module:function(*args, **kwargs)` (a module of experiments/) in a fresh Python process
    under `allocator` (plus `env`'s variables) and return its JSON-able result: each measurement
    gets its own peak memory and malloc, and no compile cache of this process. A failure raises
    SystemExit with its stderr, or with errors="row" returns {"error": its last stderr line}."""
    from psreg_jax.runtime.allocator import process_environment

    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "result.json"
        spec = pathlib.Path(tmp) / "call.json"
        spec.write_text(json.dumps({"target": target, "args": list(args), "kwargs": kwargs, "out": str(out)}))
        child = {**process_environment(allocator), **(env or {})}
        child["PYTHONPATH"] = os.pathsep.join([str(EXPERIMENTS), str(REPO), child.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        proc = subprocess.run([sys.executable, str(EXPERIMENTS / "harness.py"), str(spec)], env=child, cwd=REPO,
                              capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0 or not out.is_file():
            if errors == "row":  # a row that cannot run here (e.g. out of memory) says why
                return {"error": (proc.stderr.strip().splitlines() or ["no output"])[-1][:300]}
            raise SystemExit(f"{target} failed in its process (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
        return json.loads(out.read_text())


def _run_call(spec_path: str) -> None:
    spec = json.loads(pathlib.Path(spec_path).read_text())
    module, _, name = spec["target"].partition(":")
    result = getattr(importlib.import_module(module), name)(*spec["args"], **spec["kwargs"])
    pathlib.Path(spec["out"]).write_text(json.dumps(result))


if __name__ == "__main__":
    _run_call(sys.argv[1])
