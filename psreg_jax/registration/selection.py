"""Which estimate a prior-guided registration returns (NumPy, outside jit).

A registration runs paths: the first one from the prior, and (prior.fallback = 'search', when the
first answer is weak) one from each pose-search seed. Each path gives candidates, (name, [4, 4]):
its prior, then every valid pass. The policy here chooses among them:

    answer = first_path_answer(out, candidates, fitness, cfg, n)  # prior.select on the first path
    if needs_search(answer, cfg.prior):
        answer = answer_after_search(answer, search_paths, fitness, cfg)

`Answer` carries what the result reports: the chosen path's outputs (out["transform"] the answer),
every candidate with its fitness, its path's inlier ratio and its path number.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from psreg_jax.config import Config
from psreg_jax.metrics import inlier_ratio
from psreg_jax.registration.confidence import (confidence_score, fitness_margin, select_after_search,
                                               select_after_search_by_agreement, select_after_search_by_confidence)


@dataclasses.dataclass
class Answer:
    """A registration's answer and everything considered for it."""
    out: dict  # the outputs of the path the answer came from, out["transform"] the answer [4, 4]
    chosen: str  # which candidate: "pass k", "prior", "first pass k", "search pass k", ...
    candidates: list  # [(name, [4, 4])] of every path
    scores: list  # the fitness of each candidate
    irs: list  # each candidate's inlier ratio under its own path's correspondences
    paths: list  # each candidate's path: 0 the first one, j the search's j-th seed's
    first: dict  # the first path's answer: fitness, margin, inlier_ratio, confidence, transform
    own: int = 0  # the path of the answer


def path_inlier_ratios(out: dict, candidates, radius: float) -> list[float]:
    """The inlier ratio of one path's (last pass's) correspondences under each candidate's transform."""
    m = np.asarray(out["corr_valid"], bool)
    ref_c, src_c = np.asarray(out["ref_corr_points"])[m], np.asarray(out["src_corr_points"])[m]
    return [inlier_ratio(ref_c, src_c, np.asarray(t, np.float64), radius) for _, t in candidates]


def answer_summary(weights, out: dict, candidates, scores, fit: float, radius: float) -> dict:
    """fitness, margin (over `candidates`), inlier_ratio and confidence of a path's answer out["transform"]."""
    t = np.asarray(out["transform"], np.float64)
    ir = path_inlier_ratios(out, [("answer", t)], radius)[0]
    margin = fitness_margin([*candidates, ("answer", t)], [*scores, fit], len(candidates))
    return {"fitness": float(fit), "margin": margin, "inlier_ratio": float(ir),
            "confidence": confidence_score(weights, fit, margin, ir), "transform": t.tolist()}


def first_path_answer(out: dict, candidates, fitness, cfg: Config, passes: int) -> Answer:
    """The first path's answer: its last pass's (prior.select = 'last'; `passes` were run), or the
    fittest candidate's, the prior kept unless a pass fits better by prior.select_gain
    (prior.select = 'fitness')."""
    p = cfg.prior
    scores = [fitness(t) for _, t in candidates]
    out = dict(out)
    if p.select == "fitness":
        best = max(range(len(scores)), key=lambda i: (scores[i], i))
        if best != 0 and scores[best] < scores[0] + p.select_gain:  # candidates[0] is the prior
            best = 0
        chosen, out["transform"] = candidates[best]
        out["valid"] = bool(out["valid"]) or chosen == "prior"
    else:
        chosen = f"pass {passes}"
    radius = cfg.model.acceptance_radius
    first = answer_summary(cfg.eval.confidence_weights, out, candidates, scores, fitness(out["transform"]), radius)
    return Answer(out, chosen, list(candidates), scores, path_inlier_ratios(out, candidates, radius),
                  [0] * len(candidates), first)


def needs_search(answer: Answer, p) -> bool:
    """Whether the pose search runs (prior.fallback = 'search'): the first answer's confidence below
    prior.search_below_confidence (when set), else its fitness below prior.fallback_below."""
    first = answer.first
    weak = (first["confidence"] < p.search_below_confidence if p.search_below_confidence > 0
            else first["fitness"] < p.fallback_below)
    return p.fallback == "search" and weak


def answer_after_search(first: Answer, search_paths, fitness, cfg: Config) -> Answer:
    """The answer among the first path's candidates and every search path's (prior.search_select).

    search_paths: one (outputs, candidates) per seed, candidates[0] its seed."""
    p, radius, weights = cfg.prior, cfg.model.acceptance_radius, cfg.eval.confidence_weights
    irs, paths = list(first.irs), list(first.paths)
    search, path_outs = [], []
    for j, (found_out, found_candidates) in enumerate(search_paths):
        tag = "search" if j == 0 else f"search seed {j + 1}"
        path = [(tag, found_candidates[0][1])] + [(f"{tag} {name}", t) for name, t in found_candidates[1:]]
        irs += path_inlier_ratios(found_out, path, radius)
        search += path
        path_outs += [found_out] * len(path)
        paths += [j + 1] * len(path)
    n_first = len(first.candidates)
    every = [(f"first {name}", t) for name, t in first.candidates] + search
    out, chosen = first.out, first.chosen
    if p.search_select in ("confidence", "agreement"):
        every_scores = first.scores + [fitness(t) for _, t in search]
        if p.search_select == "confidence":
            best, _ = select_after_search_by_confidence(every, every_scores, irs, n_first,
                                                        first.first["confidence"], weights)
        else:
            best, _ = select_after_search_by_agreement(every, every_scores, irs, paths,
                                                       first.first["confidence"], weights)
        chosen, t_best = (f"first {chosen}", out["transform"]) if best is None else every[best]
    else:
        best, every_scores = select_after_search(every, fitness, n_first, first.first["fitness"],
                                                 p.search_gain, p.search_tie)
        chosen, t_best = every[best]
    own = 0
    if chosen.startswith("search"):
        out = path_outs[best - n_first]
        own = paths[best]
    out = {**out, "transform": t_best, "valid": bool(out["valid"]) or "pass" not in chosen}
    return Answer(out, chosen, every, every_scores, irs, paths, first.first, own)
