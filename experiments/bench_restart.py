"""Benchmark: how soon a resumed training run takes its first step.

    python experiments/bench_restart.py [--config configs/demo.py] [--restarts 3] [--prewarm on off]
                                        [--workdir DIR] [--set KEY=VALUE ...] [--json]

Trains CONFIG for 2 steps in a fresh workdir (its step compiled once: the persistent compile
cache and WORKDIR/compiled are filled), then restarts it --restarts times per --prewarm setting,
the settings alternated: each restart cuts the run back to checkpoint 1 and runs
`python -m psreg_jax.train` in a fresh process, which resumes and takes step 2. Per restart:
`process_s` = from launching the process to its "first step" line (imports included),
`after_start_s` = what the run prints (from `train_and_evaluate`'s start), `after_batch_s` = from
its first batch being ready to the finished first step (the restart target: <= 10 s), and whether
the step's program was loaded ahead (`train.prewarm_step`, psreg_jax/training/exported_step.py).
The first (compiling) run is reported as row `compile`.
"""

from __future__ import annotations

import pathlib
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from harness import REPO as ROOT, bench_parser, emit

LINE = re.compile(r"first step ([\d.]+) s after start, ([\d.]+) s after its batch was ready \(compile cache: "
                  r"(\d+) hits, (\d+) misses(; step program loaded ahead)?\)")


def run_once(config: str, workdir: pathlib.Path, overrides: list[str]) -> dict:
    """One `python -m psreg_jax.train` process; the parsed "first step" line and its timings."""
    cmd = [sys.executable, "-m", "psreg_jax.train", f"--config={config}", f"--workdir={workdir}",
           *(f"--config.{o}" for o in overrides)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    row, tail = None, []
    for line in proc.stdout:
        tail = (tail + [line])[-40:]
        m = LINE.search(line)
        if m and row is None:
            row = {"process_s": round(time.perf_counter() - t0, 2), "after_start_s": float(m.group(1)),
                   "after_batch_s": float(m.group(2)), "cache_hits": int(m.group(3)),
                   "cache_misses": int(m.group(4)), "loaded_ahead": bool(m.group(5))}
    if proc.wait() != 0 or row is None:
        raise SystemExit(f"training run failed (exit {proc.returncode}): {' '.join(cmd)}\n{''.join(tail)}")
    row["process_total_s"] = round(time.perf_counter() - t0, 2)
    return row


def cut_back_to_step_one(workdir: pathlib.Path) -> None:
    for step in (workdir / "checkpoints").iterdir():
        if step.name.isdigit() and int(step.name) > 1:
            shutil.rmtree(step)


def main(argv=None) -> int:
    parser = bench_parser(__doc__, repeats=None)
    parser.add_argument("--config", default="configs/demo.py")
    parser.add_argument("--restarts", type=int, default=3, help="restarts per --prewarm setting")
    parser.add_argument("--prewarm", nargs="+", default=["on", "off"], choices=["on", "off"])
    parser.add_argument("--workdir", help="keep the run here (default: a temporary folder, removed)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="more config overrides, e.g. data.read_threads=2")
    args = parser.parse_args(argv)

    workdir = pathlib.Path(args.workdir) if args.workdir else pathlib.Path(tempfile.mkdtemp(prefix="bench_restart_"))
    base = ["train.num_steps=2", "train.ckpt_every=1", "train.log_every=1", "train.max_to_keep=3",
            "train.tensorboard=False", "train.eval_every=None", *args.set]
    rows = []
    try:
        if (workdir / "checkpoints").is_dir():
            raise SystemExit(f"{workdir} already holds a run; give a new --workdir")
        rows.append({"setting": "compile", **run_once(args.config, workdir, base)})
        for i in range(args.restarts):
            for setting in args.prewarm:
                cut_back_to_step_one(workdir)
                row = run_once(args.config, workdir, [*base, f"train.prewarm_step={setting == 'on'}"])
                rows.append({"setting": f"prewarm {setting}", "restart": i + 1, **row})
                if not args.json:
                    print(rows[-1], flush=True)
    finally:
        if not args.workdir:
            shutil.rmtree(workdir, ignore_errors=True)
    for row in rows:
        row["config"] = args.config
    if args.json:
        emit(rows, True)
        return 0
    print(f"\n{args.config}: compiling run, first step {rows[0]['after_start_s']} s after start "
          f"({rows[0]['cache_misses']} cache misses)")
    print("| setting | restarts | process start -> first step s | run start -> first step s | "
          "batch ready -> first step s (target <= 10) |")
    print("|---|---|---|---|---|")
    for setting in args.prewarm:
        got = [r for r in rows if r["setting"] == f"prewarm {setting}"]
        cell = lambda k: " / ".join(f"{r[k]:.1f}" for r in got) + f" (median {statistics.median(r[k] for r in got):.1f})"  # noqa: E731
        print(f"| prewarm {setting} | {len(got)} | {cell('process_s')} | {cell('after_start_s')} | "
              f"{cell('after_batch_s')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
