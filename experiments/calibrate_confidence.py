"""Choose `eval.min_fitness` on validation pairs: the fitness below which a registration is reported
valid=False (psreg_jax.confidence).

    python -m psreg_jax.evaluate --config configs/objects.py --model objects --splits furniture_val \
        --methods model --out runs/val_objects
    python experiments/calibrate_confidence.py runs/val_objects/partial/furniture_val.jsonl [more.jsonl ...] \
        [--method "objects (LGR)"] [--score fitness|margin] [--max-false-accept 0.1] [--json]

Reads the per-pair rows an evaluation writes (OUT/partial/<split>.jsonl): each model row holds the
fitness (and, after a pose search, the margin) of its estimate and whether the estimate succeeded;
--score picks the one to threshold (eval.min_fitness or eval.min_margin). For every threshold it prints how many
wrong estimates would still be accepted (false accepts, over all wrong ones) and how many right ones
would be rejected; the choice is the smallest threshold whose false-accept rate is at most
--max-false-accept. Test splits are refused: a threshold is chosen on validation pairs only.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

import numpy as np

TEST_SPLIT = re.compile(r"(^|[_+])test|3DMatch|3DLoMatch", re.IGNORECASE)


def read_rows(paths, method: str | None, score: str = "fitness") -> list[dict]:
    rows = []
    for p in map(pathlib.Path, paths):
        if TEST_SPLIT.search(p.stem):
            raise SystemExit(f"calibrate_confidence: {p.name} is a test split; calibrate on validation pairs only")
        if not p.is_file():
            raise SystemExit(f"calibrate_confidence: {p} not found")
        for line in p.read_text().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            for r in entry["rows"]:
                if r.get(score) is not None and r[score] == r[score] and (method is None or r["method"] == method):
                    rows.append(r)
    if not rows:
        raise SystemExit(f"calibrate_confidence: no model rows with a {score} (evaluate with this version; a margin "
                         f"needs the pose search)")
    return rows


def threshold_table(fitness: np.ndarray, success: np.ndarray, thresholds) -> list[dict]:
    out = []
    for t in thresholds:
        accept = fitness >= t
        wrong, right = ~success, success
        out.append({"min_fitness": float(t), "accepted": float(accept.mean()),
                    "false_accept": float((accept & wrong).sum() / max(wrong.sum(), 1)),
                    "false_reject": float((~accept & right).sum() / max(right.sum(), 1)),
                    "precision": float((accept & right).sum() / max(accept.sum(), 1))})
    return out


def choose(table: list[dict], max_false_accept: float) -> dict:
    ok = [r for r in table if r["false_accept"] <= max_false_accept]
    return min(ok, key=lambda r: r["min_fitness"]) if ok else table[-1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("partial", nargs="+", help="OUT/partial/<validation split>.jsonl files of evaluations")
    p.add_argument("--method", default=None, help="only rows of this method label (default: every model row)")
    p.add_argument("--score", choices=["fitness", "margin"], default="fitness")
    p.add_argument("--max-false-accept", type=float, default=0.1)
    p.add_argument("--json", action="store_true", help="print the table as a JSON list of rows")
    args = p.parse_args(argv)
    rows = read_rows(args.partial, args.method, args.score)
    fitness = np.array([r[args.score] for r in rows], np.float64)
    success = np.array([bool(r["success"]) for r in rows])
    table = threshold_table(fitness, success, np.round(np.arange(0.0, 1.0001, 0.05), 2))
    best = choose(table, args.max_false_accept)
    if args.json:
        print(json.dumps([{**r, "chosen": r is best, "pairs": len(rows)} for r in table]))
        return 0
    print(f"{len(rows)} validation estimates, {success.mean():.1%} right; {args.score} right: median "
          f"{np.median(fitness[success]) if success.any() else float('nan'):.3f}, wrong: median "
          f"{np.median(fitness[~success]) if (~success).any() else float('nan'):.3f}")
    print(f"| min_{args.score} | accepted | false accepts (of wrong) | false rejects (of right) | right among accepted |")
    print("|---|---|---|---|---|")
    for r in table:
        mark = " **chosen**" if r is best else ""
        print(f"| {r['min_fitness']:.2f}{mark} | {r['accepted']:.1%} | {r['false_accept']:.1%} | "
              f"{r['false_reject']:.1%} | {r['precision']:.1%} |")
    print(f"chosen: eval.min_{args.score} = {best['min_fitness']:.2f} (false accepts <= {args.max_false_accept:.0%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
