"""Collate object evaluations (psreg-evaluate's results.json) into one markdown table, with
how many wrong estimates were still reported valid (of the wrong ones) and the share of right ones
among the valid.

    python experiments/pose_tables.py "LABEL=DIR[:METHOD=NAME;...]" ... [--splits a,b] [--json]

Each argument names an evaluation folder and the rows to take from it, renamed:
`"any pose, p_keep 0.7=runs/pose/so3_p0.7_search:objects (LGR)=shipped model (LGR)"`.
Renames are separated by ";". Without METHOD=NAME every method of the folder is taken under its own label.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np


def parse(spec: str):
    label, _, rest = spec.partition("=")
    folder, _, methods = rest.partition(":")
    renames = dict(m.split("=", 1) for m in methods.split(";")) if methods else None
    return label, pathlib.Path(folder), renames


def rows_of(label, folder, renames, splits):
    res = json.loads((folder / "results.json").read_text())
    out = []
    for split, entry in res["splits"].items():
        if splits and split not in splits:
            continue
        for method, s in entry["summary"].items():
            if renames is not None and method not in renames:
                continue
            pairs = [p for p in entry["pairs"] if p["method"] == method]
            judged = [p for p in pairs if "valid" in p]
            wrong = [p for p in judged if not p["success"]]
            valid = [p for p in judged if p["valid"]]
            out.append({"group": label, "split": split, "method": renames[method] if renames else method,
                        "pairs": s["pairs"], "rre_median": s["rre_median"], "rre_mean": s["rre_mean"],
                        "rte_median": s["rte_median"], "cd": s["cd_mean"], "success": s["success_rate"],
                        "wrong_valid": (float(np.mean([p["valid"] for p in wrong])) if wrong else None),
                        "wrong_valid_count": sum(bool(p["valid"]) for p in wrong) if judged else None,
                        "wrong_count": len(wrong) if judged else None,
                        "right_among_valid": (float(np.mean([p["success"] for p in valid])) if valid else None),
                        "s_per_pair": s["time_s_mean"]})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("specs", nargs="+")
    p.add_argument("--splits", default="")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    splits = set(filter(None, args.splits.split(",")))
    rows = [r for spec in args.specs for r in rows_of(*parse(spec), splits)]
    if args.json:
        print(json.dumps(rows))
        return 0
    print("| setting | split (pairs) | method | RRE median (deg) | RRE mean | RTE median | CD | success | "
          "wrong but valid | right among valid | s/pair |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        wv = "-" if r["wrong_count"] is None else f"{r['wrong_valid_count']} / {r['wrong_count']}"
        rv = "-" if r["right_among_valid"] is None else f"{r['right_among_valid']:.1%}"
        print(f"| {r['group']} | {r['split']} ({r['pairs']}) | {r['method']} | {r['rre_median']:.2f} | "
              f"{r['rre_mean']:.2f} | {r['rte_median']:.4f} | {r['cd']:.5f} | {r['success']:.1%} | {wv} | {rv} | "
              f"{r['s_per_pair']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
