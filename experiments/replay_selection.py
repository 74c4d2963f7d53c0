"""Replay which estimate a scan registration returns, from the rows of experiments/scans_protocol.py
(every estimate considered, with its fitness and its error), without running the model again.

For each pose: the fittest estimate with prior.select_gain = g (a pass replaces the prior only when
it fits better by g), the prior alone, the last pass, and the best any rule could do (oracle).
With --also METHOD, the estimates of a second registration of the same pairs (another prior) join
the candidates: the fittest of both paths, each path's prior kept unless a pass beats it by g.

    python experiments/replay_selection.py ROWS.jsonl [MORE.jsonl] --method "register(prior=fpfh_sc2)" \
        [--also "register()"] [--gains 0,0.02,0.05,0.1]
"""

from __future__ import annotations

import argparse
import json

from psreg_jax.metrics import threedmatch_recall

RR_RMSE = 0.2


def choose(candidates: list[dict], gain: float) -> dict:
    """The fittest candidate; candidates[0] (the prior) unless another beats it by `gain`."""
    best = max(range(len(candidates)), key=lambda i: (candidates[i]["fitness"], i))
    if best != 0 and candidates[best]["fitness"] < candidates[0]["fitness"] + gain:
        best = 0
    return candidates[best]


def recall(rows: list[dict], picked: list[dict]) -> float:
    ok = [p["rmse"] < RR_RMSE for p in picked]
    return threedmatch_recall(ok, [r["scene"] for r in rows], [r["ref_frame"] for r in rows],
                              [r["src_frame"] for r in rows])["rr"]


def replay(rows: list[dict], method: str, also: str | None, gains) -> list[tuple[str, str, float]]:
    out = []
    for pose in dict.fromkeys(r["pose"] for r in rows):
        main = {r["index"]: r for r in rows if r["method"] == method and r["pose"] == pose}
        other = {r["index"]: r for r in rows if also and r["method"] == also and r["pose"] == pose}
        keys = sorted(k for k in main if not also or k in other)
        rs = [main[k] for k in keys]
        if not rs:
            continue
        for g in gains:
            out.append((pose, f"{method}: fittest, gain {g:g}", recall(rs, [choose(r["candidates"], g) for r in rs])))
            if also:
                picked = []
                for k in keys:  # each path's own choice, then the fitter of the two
                    a, b = choose(main[k]["candidates"], g), choose(other[k]["candidates"], g)
                    picked.append(a if a["fitness"] >= b["fitness"] else b)
                out.append((pose, f"{method} + {also}: fitter of the two, gain {g:g}", recall(rs, picked)))
        out.append((pose, f"{method}: the prior", recall(rs, [r["candidates"][0] for r in rs])))
        out.append((pose, f"{method}: the last pass", recall(rs, [r["candidates"][-1] for r in rs])))
        cands = [r["candidates"] + (other[k]["candidates"] if also else []) for k, r in zip(keys, rs)]
        out.append((pose, "oracle (any candidate right)", recall(rs, [min(c, key=lambda x: x["rmse"]) for c in cands])))
        if also:
            out.append((pose, f"{also}: fittest, gain 0", recall(rs, [choose(other[k]["candidates"], 0.0) for k in keys])))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", nargs="+")
    ap.add_argument("--method", required=True)
    ap.add_argument("--also")
    ap.add_argument("--gains", default="0,0.02,0.05,0.1")
    args = ap.parse_args(argv)
    rows = [json.loads(line) for path in args.rows for line in open(path) if line.strip()]
    print("| pose | rule | RR (scene mean) |\n|---|---|---|")
    for pose, rule, rr in replay(rows, args.method, args.also, [float(g) for g in args.gains.split(",")]):
        print(f"| {pose} | {rule} | {100 * rr:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
