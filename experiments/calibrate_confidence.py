"""Choose, on validation pairs, how far a registration is trusted (psreg_jax.registration.confidence):
`eval.min_fitness` / `eval.min_margin`, the weights of the logistic `confidence` and its
`eval.min_confidence`, and the pose search's `prior.search_gain`.

    psreg-evaluate --config configs/objects.py --model objects --splits furniture_val \
        --methods model --out runs/val_objects
    python experiments/calibrate_confidence.py runs/val_objects/partial/furniture_val.jsonl [more.jsonl ...] \
        [--method "objects (LGR)"] [--score fitness|margin|confidence] [--max-false-accept 0.1] [--json]
    python experiments/calibrate_confidence.py VAL.jsonl [more.jsonl ...] --search-gain [--json]
    python experiments/calibrate_confidence.py VAL.jsonl [more.jsonl ...] --search-policy [--json]

Reads the per-pair rows an evaluation writes (OUT/partial/<split>.jsonl): each model row holds the
fitness, margin and inlier ratio of its estimate and whether the estimate succeeded, and every
estimate the registration considered (`candidates`, with their fitness and success).
--score picks what to threshold: fitness or margin directly, or `confidence`: a logistic
regression of success on (fitness, margin, inlier ratio) is fitted first (its weights printed as
the `--set eval.confidence_weights=...` to use). For every threshold it prints how many wrong
estimates would still be accepted (false accepts, over all wrong ones) and how many right ones
would be rejected; the choice is the smallest threshold whose false-accept rate is at most
--max-false-accept. --search-gain replays each pose search's choice from its candidates for
gains 0 .. 0.3 (a search estimate replaces the first ones only when it fits better by the gain)
and prints the success per file and on average; the choice is the gain with the best average.
--search-policy compares when to search and what comes back after: the fitness trigger
(prior.fallback_below) with the fitness choice and its gain, against the confidence trigger
(prior.search_below_confidence) with the confidence choice (prior.search_select = confidence) or
the agreement choice (agreement), from 1 up to as many seeds as the rows' search ran
(prior.search_seeds); it needs evaluations that searched every pair (--set
prior.search_below_confidence=1.0, or prior.fallback_below=1.0), which record the first answer
(`first_answer`) and every candidate's inlier ratio, and --weights (the shipped
eval.confidence_weights); it counts the wrong estimates that would still come back valid (confidence
at least --min-confidence). The choice is the setting with the best average; ties: fewer wrong but
valid, then fewer seeds, then the smaller threshold. --always-search keeps the settings that search
every pair;
--refit fits the confidence again on the estimates the chosen setting returns and prints its
weights and the threshold table.
Test splits are refused: everything is chosen on validation pairs only.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

import numpy as np

from psreg_jax.registration.confidence import (CONFIDENCE_FEATURES, confidence_score, fit_confidence, fitness_margin,
                                  select_after_search_by_agreement, select_after_search_by_confidence)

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


def replay_choice(row: dict, gain: float) -> bool | None:
    """Success of the estimate a registration would return with prior.search_gain = gain, from its
    candidates (the first path's "first ..." and the search's "search ..."); None without a search."""
    cands = row.get("candidates") or []
    if not any(c["name"].startswith("search") for c in cands):
        return None
    fit = [c["fitness"] for c in cands]
    best = max(range(len(cands)), key=lambda i: (fit[i], i))
    first = [i for i, c in enumerate(cands) if c["name"].startswith("first")]
    if cands[best]["name"].startswith("search") and first:
        last = [i for i in first if cands[i]["name"].startswith("first pass")]
        first_fit = fit[last[-1]] if last else max(fit[i] for i in first)
        if fit[best] < first_fit + gain:
            best = max(first, key=lambda i: (fit[i], i))
    return bool(cands[best]["success"])


def search_gain_table(files: dict[str, list[dict]], gains) -> list[dict]:
    """Per gain: the success rate on each file's rows (pairs without a search keep theirs)."""
    out = []
    for g in gains:
        per = {}
        for name, rows in files.items():
            got = [replay_choice(r, g) for r in rows]
            per[name] = float(np.mean([r["success"] if x is None else x for r, x in zip(rows, got)]))
        out.append({"search_gain": float(g), "success": per, "mean": float(np.mean(list(per.values())))})
    return out


def search_seed(name: str) -> int:
    """0 for a first-path candidate, j for one of the pose search's j-th seed's path."""
    if not name.startswith("search"):
        return 0
    m = re.match(r"search seed (\d+)", name)
    return int(m.group(1)) if m else 1


def replay_policy(row: dict, trigger: str, threshold: float, select: str, weights, gain: float = 0.0,
                  seeds: int | None = None) -> bool:
    """Success of what a registration would return when it searches on trigger ('fitness': the first
    answer's fitness below threshold; 'confidence': its confidence below threshold), runs the passes
    from `seeds` seeds (None: as many as the row has) and then chooses by `select` ('fitness' with
    `gain`, 'confidence' or 'agreement'), from a row that searched every pair."""
    return replay_answer(row, trigger, threshold, select, weights, gain, seeds)[0]


def replay_answer(row: dict, trigger: str, threshold: float, select: str, weights, gain: float = 0.0,
                  seeds: int | None = None) -> tuple[bool, float, tuple[float, float, float]]:
    """(success, confidence, its features (fitness, margin, inlier ratio)) of the estimate
    `replay_policy` returns; the margin is over the first path's estimates and those of the
    search path the answer came from, as `Registrar.register_arrays` computes it."""
    first, cands = row["first_answer"], row["candidates"]
    if seeds is not None:
        cands = [c for c in cands if search_seed(c["name"]) <= seeds]
    value = first["fitness"] if trigger == "fitness" else first["confidence"]
    search = [i for i, c in enumerate(cands) if c["name"].startswith("search")]
    if value >= threshold or not search:
        return (bool(first["success"]), first.get("confidence", float("nan")),
                (first["fitness"], first["margin"], first["inlier_ratio"]))
    fit = [c["fitness"] for c in cands]
    irs = [c["inlier_ratio"] for c in cands]
    ts = [(c["name"], np.asarray(c["transform"], np.float64)) for c in cands]
    if select == "fitness":
        best = max(range(len(cands)), key=lambda i: (fit[i], i))
        if best in search and fit[best] < first["fitness"] + gain:  # the fittest of the first path's
            best = max((i for i in range(len(cands)) if i not in search), key=lambda i: (fit[i], i))
    elif select == "agreement":
        best, _ = select_after_search_by_agreement(ts, fit, irs, [search_seed(c["name"]) for c in cands],
                                                   first["confidence"], weights)
    else:
        best, _ = select_after_search_by_confidence(ts, fit, irs, search[0], first["confidence"], weights)
    if best is None:  # the first answer stays: the first path's candidate that is it
        best = min(range(search[0]), key=lambda i: (abs(fit[i] - first["fitness"]) + abs(irs[i] - first["inlier_ratio"]), -i))
        ok = bool(first["success"])
    else:
        ok = bool(cands[best]["success"])
    # as a registration computes it: over the first path's estimates and those of the answer's path
    near = [i for i, c in enumerate(cands) if search_seed(c["name"]) in (0, search_seed(cands[best]["name"]))]
    margin = fitness_margin([ts[i] for i in near], [fit[i] for i in near], near.index(best))
    return ok, confidence_score(weights, fit[best], margin, irs[best]), (fit[best], margin, irs[best])


ALWAYS = 1.01  # a confidence trigger above any confidence: every pair is searched


def search_policy_table(files: dict[str, list[dict]], weights, min_confidence: float = 0.65,
                        always: bool = False) -> list[dict]:
    most = max(search_seed(c["name"]) for rows in files.values() for r in rows for c in r["candidates"])
    settings = [] if always else [("fitness", 0.6, "fitness", g, 1) for g in (0.0, 0.12)]
    settings += [("confidence", t, "confidence", 0.0, 1)
                 for t in ((ALWAYS,) if always else (0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.8, 0.9, ALWAYS))]
    counts = sorted({1, *(k for k in (2, 4, 8, 16) if k < most), most})
    settings += [("confidence", t, sel, 0.0, k) for sel in ("confidence", "agreement") for k in counts
                 for t in ((ALWAYS,) if always else (0.65, ALWAYS)) if (sel, k) != ("confidence", 1)]
    out = []
    for trig, thr, sel, gain, k in settings:
        got = {n: [replay_answer(r, trig, thr, sel, weights, gain, k) for r in rows] for n, rows in files.items()}
        per = {n: float(np.mean([a[0] for a in g])) for n, g in got.items()}
        wrong = [a[1] for g in got.values() for a in g if not a[0]]
        right = [a[1] for g in got.values() for a in g if a[0]]
        searched = float(np.mean([(r["first_answer"]["fitness"] if trig == "fitness" else r["first_answer"]["confidence"])
                                  < thr for rows in files.values() for r in rows]))
        out.append({"trigger": trig, "threshold": thr, "select": sel, "search_gain": gain, "seeds": k,
                    "success": per, "searched": searched, "mean": float(np.mean(list(per.values()))),
                    "wrong_valid": [int(np.sum(np.asarray(wrong) >= min_confidence)), len(wrong)],
                    "right_valid": [int(np.sum(np.asarray(right) >= min_confidence)), len(right)]})
    return out


def confidence_features(rows: list[dict]) -> np.ndarray:
    """[N, 3] (fitness, margin, inlier ratio) of the rows' estimates."""
    return np.array([[r["fitness"], r["margin"], r["model_inlier_ratio"]] for r in rows], np.float64)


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
    p.add_argument("--score", choices=["fitness", "margin", "confidence"], default="fitness")
    p.add_argument("--search-gain", action="store_true", help="choose prior.search_gain instead")
    p.add_argument("--search-policy", action="store_true",
                   help="choose when to search and what comes back (fitness vs confidence)")
    p.add_argument("--weights", default="", help="--search-policy: the confidence weights, 4 numbers 'w0,w1,w2,w3'")
    p.add_argument("--max-false-accept", type=float, default=0.1)
    p.add_argument("--always-search", action="store_true",
                   help="--search-policy: only settings that search every pair")
    p.add_argument("--refit", action="store_true",
                   help="--search-policy: refit the confidence on the chosen setting's answers")
    p.add_argument("--min-confidence", type=float, default=0.65,
                   help="--search-policy: the eval.min_confidence under which a result is not valid")
    p.add_argument("--json", action="store_true", help="print the table as a JSON list of rows")
    args = p.parse_args(argv)
    if args.search_gain:
        return search_gain_main(args)
    if args.search_policy:
        return search_policy_main(args)
    rows = read_rows(args.partial, args.method, "fitness" if args.score == "confidence" else args.score)
    success = np.array([bool(r["success"]) for r in rows])
    weights = None
    if args.score == "confidence":
        rows = [r for r in rows if np.all(np.isfinite(confidence_features([r])))]
        success = np.array([bool(r["success"]) for r in rows])
        feats = confidence_features(rows)
        weights = fit_confidence(feats, success)
        fitness = np.array([confidence_score(weights, *f) for f in feats])
    else:
        fitness = np.array([r[args.score] for r in rows], np.float64)
    table = threshold_table(fitness, success, np.round(np.arange(0.0, 1.0001, 0.05), 2))
    best = choose(table, args.max_false_accept)
    if args.json:
        extra = {} if weights is None else {"confidence_weights": [float(w) for w in weights]}
        print(json.dumps([{**r, "chosen": r is best, "pairs": len(rows), **extra} for r in table]))
        return 0
    if weights is not None:
        print("confidence = sigmoid(" + " + ".join(
            f"{w:.3f}" + ("" if k is None else f" {k}") for w, k in zip(weights, (None, *CONFIDENCE_FEATURES))) + ")")
        print("--set \"eval.confidence_weights=(" + ", ".join(f"{w:.4f}" for w in weights) + ")\"")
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


def search_gain_main(args) -> int:
    files = {}
    for path in args.partial:
        rows = read_rows([path], args.method)
        if not any(replay_choice(r, 0.0) is not None for r in rows):
            raise SystemExit(f"calibrate_confidence: {path} has no pose search's candidates (evaluate with "
                             f"prior.fallback=search and this version)")
        replays = [(replay_choice(r, r["search_gain"]), bool(r["success"])) for r in rows if "search_gain" in r]
        off = sum(got is not None and got != ran for got, ran in replays)
        if off:  # a last pass that LGR rejected is no candidate: the replay then starts from the one before
            print(f"{path}: {off} of {len(replays)} replays at the gain that ran differ from the row", file=sys.stderr)
        files[pathlib.Path(path).parent.parent.name + "/" + pathlib.Path(path).stem] = rows
    table = search_gain_table(files, np.round(np.arange(0.0, 0.3001, 0.02), 2))
    best = max(table, key=lambda r: (round(r["mean"], 9), -r["search_gain"]))
    if args.json:
        print(json.dumps([{**r, "chosen": r is best} for r in table]))
        return 0
    names = list(files)
    print("| search_gain | " + " | ".join(f"{n} ({len(files[n])})" for n in names) + " | mean |")
    print("|---|" + "---|" * (len(names) + 1))
    for r in table:
        mark = " **chosen**" if r is best else ""
        print(f"| {r['search_gain']:.2f}{mark} | " + " | ".join(f"{r['success'][n]:.1%}" for n in names)
              + f" | {r['mean']:.1%} |")
    print(f"chosen: prior.search_gain = {best['search_gain']:.2f} (the best mean success; ties: the smaller gain)")
    return 0


RETURNS = {"fitness": lambda r: "fittest" + (f" (gain {r['search_gain']:.2f})" if r["search_gain"] else ""),
           "confidence": lambda r: "most confident", "agreement": lambda r: "most agreed-with, if more confident"}


def search_policy_main(args) -> int:
    weights = tuple(float(x) for x in args.weights.replace("(", "").replace(")", "").split(",") if x.strip())
    if len(weights) != 4:
        raise SystemExit("calibrate_confidence: --search-policy needs --weights w0,w1,w2,w3 (eval.confidence_weights)")
    files = {}
    for path in args.partial:
        rows = read_rows([path], args.method)
        if not all("first_answer" in r and any(c["name"].startswith("search") for c in r["candidates"]) for r in rows):
            raise SystemExit(f"calibrate_confidence: {path}: every pair needs the first answer and a search "
                             f"(evaluate with --set prior.fallback=search --set prior.fallback_below=1.0)")
        files[pathlib.Path(path).parent.parent.name + "/" + pathlib.Path(path).stem] = rows
    table = search_policy_table(files, weights, args.min_confidence, args.always_search)
    best = max(table, key=lambda r: (round(r["mean"], 9), -r["wrong_valid"][0], -r["seeds"], -r["threshold"]))
    refit = refit_confidence(files, best, weights, args.max_false_accept) if args.refit else None
    if args.json:
        print(json.dumps([{**r, "chosen": r is best, **({"refit": refit} if r is best and refit else {})}
                          for r in table]))
        return 0
    names = list(files)
    print("| search when | seeds | then return | " + " | ".join(f"{n} ({len(files[n])})" for n in names)
          + " | mean | pairs searched | wrong but valid | right and valid |")
    print("|---|---|---|" + "---|" * (len(names) + 4))
    for r in table:
        mark = " **chosen**" if r is best else ""
        print(f"| {r['trigger']} < {r['threshold']:.2f}{mark} | {r['seeds']} | {RETURNS[r['select']](r)} | "
              + " | ".join(f"{r['success'][n]:.1%}" for n in names) + f" | {r['mean']:.1%} | {r['searched']:.0%} | {r['wrong_valid'][0]} / {r['wrong_valid'][1]} | "
              f"{r['right_valid'][0]} / {r['right_valid'][1]} |")
    print(f"chosen: search when {best['trigger']} < {best['threshold']:.2f}, passes from {best['seeds']} seed(s), "
          f"return the {RETURNS[best['select']](best)} estimate")
    if refit:
        w, c = refit["confidence_weights"], refit["chosen"]
        print(f"refitted on the {refit['estimates']} estimates it returns: confidence = sigmoid("
              + " + ".join(f"{x:.3f}" + ("" if k is None else f" {k}") for x, k in zip(w, (None, *CONFIDENCE_FEATURES))) + ")")
        print("--set \"eval.confidence_weights=(" + ", ".join(f"{x:.4f}" for x in w) + ")\"")
        print("| min_confidence | accepted | false accepts (of wrong) | false rejects (of right) | right among accepted |")
        print("|---|---|---|---|---|")
        for r in refit["table"]:
            mark = " **chosen**" if r is c else ""
            print(f"| {r['min_fitness']:.2f}{mark} | {r['accepted']:.1%} | {r['false_accept']:.1%} | "
                  f"{r['false_reject']:.1%} | {r['precision']:.1%} |")
        print(f"chosen: eval.min_confidence = {c['min_fitness']:.2f} (false accepts <= {args.max_false_accept:.0%})")
    return 0


def refit_confidence(files: dict[str, list[dict]], setting: dict, weights, max_false_accept: float) -> dict:
    """The confidence refitted on the estimates `setting` returns (their fitness, margin over every
    estimate considered and inlier ratio), and its threshold table (`choose`)."""
    got = [replay_answer(r, setting["trigger"], setting["threshold"], setting["select"], weights,
                         setting["search_gain"], setting["seeds"]) for rows in files.values() for r in rows]
    feats = np.array([a[2] for a in got], np.float64)
    ok = np.array([a[0] for a in got], bool)
    keep = np.all(np.isfinite(feats), axis=1)
    w = fit_confidence(feats[keep], ok[keep])
    conf = np.array([confidence_score(w, *f) for f in feats[keep]])
    table = threshold_table(conf, ok[keep], np.round(np.arange(0.0, 1.0001, 0.05), 2))
    return {"confidence_weights": [float(x) for x in w], "estimates": int(keep.sum()), "table": table,
            "chosen": choose(table, max_false_accept)}


if __name__ == "__main__":
    sys.exit(main())
