"""SIGKILL a training again and again at random moments, resume it each time, and compare every
step's loss with an uninterrupted run of the same config.

    python experiments/kill_loop.py [--config configs/test.py] [--steps 12] [--kills 6] [--seed 0]
        [--workdir DIR] [--json] [--config.x=y ...]

Checkpoints are written every step (train.ckpt_every = 1), so many kills land during a save. Each
kill picks one of the next two steps and strikes 0-0.3 s after that step is logged; the run
is then restarted on the same workdir until it reaches --steps. Prints the kills survived, the restarts,
and the largest loss difference over all steps (0.0 means bit-identical losses).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]


def train_cmd(config: str, workdir: pathlib.Path, steps: int, overrides: list[str]) -> list[str]:
    return [sys.executable, "-m", "psreg_jax.train", f"--config={config}", f"--workdir={workdir}",
            f"--config.train.num_steps={steps}", "--config.train.ckpt_every=1", "--config.train.log_every=1",
            "--config.train.tensorboard=False", *overrides]


def losses(workdir: pathlib.Path) -> dict[int, float]:
    rows = {}
    path = workdir / "metrics.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            row = json.loads(line)
        except ValueError:  # a line cut by a kill
            continue
        rows[row["step"]] = row["loss"]  # a resumed run rewrites the steps after its checkpoint
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "test.py"))
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--kills", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", help="where the two runs go (default: a temporary folder)")
    ap.add_argument("--json", action="store_true", help="print one JSON row instead of text")
    args, overrides = ap.parse_known_args(argv)
    overrides = [o for o in overrides if o.startswith("--config.")]
    base = pathlib.Path(args.workdir or tempfile.mkdtemp(prefix="kill_loop_"))
    ref, victim = base / "uninterrupted", base / "killed"
    rng = random.Random(args.seed)

    done = subprocess.run(train_cmd(args.config, ref, args.steps, overrides), capture_output=True, text=True)
    if done.returncode:
        print(done.stderr[-2000:], file=sys.stderr)
        return 1

    kills, restarts = 0, 0
    while True:
        proc = subprocess.Popen(train_cmd(args.config, victim, args.steps, overrides), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
        restarts += 1
        done_steps = max(losses(victim), default=0)
        if kills < args.kills and done_steps + 1 < args.steps:
            # a random step still to come; kill a random moment after it was logged (its checkpoint
            # is being written then, or the next step runs)
            target = min(done_steps + rng.randint(1, 2), args.steps - 1)
            start = time.time()
            while proc.poll() is None and max(losses(victim), default=0) < target and time.time() - start < 900:
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.3))
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                kills += 1
                continue
        _, err = proc.communicate()
        if proc.returncode:
            print(err[-2000:], file=sys.stderr)
            return 1
        if max(losses(victim), default=0) >= args.steps:
            break

    a, b = losses(ref), losses(victim)
    missing = sorted(set(a) ^ set(b))
    diff = max((abs(a[s] - b[s]) for s in a if s in b), default=float("nan"))
    row = {"config": pathlib.Path(args.config).name, "steps": args.steps, "kills": kills, "restarts": restarts,
           "steps_compared": len(set(a) & set(b)), "steps_missing": missing, "max_loss_difference": diff}
    if args.json:
        print(json.dumps([row]))
    else:
        print(f"{kills} kills survived in {restarts} runs; {row['steps_compared']} steps compared, "
              f"max |loss difference| {diff:.3g}" + (f", steps missing: {missing}" if missing else ""))
    return 0 if not missing and diff == 0.0 else 1


if __name__ == "__main__":
    sys.exit(main())
