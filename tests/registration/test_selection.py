"""Which estimate a registration returns (registration/selection.py), on hand-made paths: the
fitness of each candidate is given, so every rule is checked without a model."""

import dataclasses

import numpy as np
import pytest

from psreg_jax.config import config_with
from psreg_jax.registration.selection import answer_after_search, first_path_answer, needs_search


def _turn(deg: float) -> np.ndarray:
    t = np.eye(4)
    a = np.deg2rad(deg)
    t[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return t


class TableFitness:
    """fitness(T) from a table keyed by T's rotation angle about z (degrees)."""

    def __init__(self, table: dict[int, float]):
        self.table = table

    def __call__(self, t) -> float:
        return self.table[int(round(np.rad2deg(np.arctan2(t[1, 0], t[0, 0]))))]


def _out(t) -> dict:
    pts = np.random.default_rng(0).normal(size=(20, 3))
    return {"transform": t, "valid": True, "corr_valid": np.ones(20, bool), "ref_corr_points": pts,
            "src_corr_points": pts}


def _cfg(**prior):
    c = config_with("prior.iterations=2")
    return dataclasses.replace(c, prior=dataclasses.replace(c.prior, **prior))


def _path(prior_deg, *pass_degs):
    cands = [("prior", _turn(prior_deg))] + [(f"pass {i + 1}", _turn(d)) for i, d in enumerate(pass_degs)]
    return _out(_turn(pass_degs[-1] if pass_degs else prior_deg)), cands


@pytest.mark.parametrize("gain, chosen", [(0.0, "pass 2"), (0.05, "pass 2"), (0.2, "prior")])
def test_fitness_selection_keeps_the_prior_unless_a_pass_is_fitter_by_the_gain(gain, chosen):
    fit = TableFitness({0: 0.5, 10: 0.55, 20: 0.6})
    ans = first_path_answer(*_path(0, 10, 20), fit, _cfg(select="fitness", select_gain=gain), 2)
    assert ans.chosen == chosen
    assert np.allclose(ans.out["transform"], _turn(0 if chosen == "prior" else 20))
    assert ans.scores == [0.5, 0.55, 0.6] and ans.paths == [0, 0, 0] and ans.first["fitness"] == fit(ans.out["transform"])


def test_last_selection_returns_the_last_pass_whatever_its_fitness():
    fit = TableFitness({0: 0.9, 10: 0.2, 20: 0.1})
    ans = first_path_answer(*_path(0, 10, 20), fit, _cfg(select="last"), 2)
    assert ans.chosen == "pass 2" and np.allclose(ans.out["transform"], _turn(20))


def test_the_search_runs_only_when_the_first_answer_is_weak():
    fit = TableFitness({0: 0.3, 10: 0.35})
    weak = first_path_answer(*_path(0, 10), fit, _cfg(select="fitness"), 1)
    assert needs_search(weak, _cfg(fallback="search", fallback_below=0.6).prior)
    assert not needs_search(weak, _cfg(fallback="search", fallback_below=0.3).prior)
    assert not needs_search(weak, _cfg(fallback="none", fallback_below=0.6).prior)


def test_after_a_search_the_fittest_estimate_of_any_path_comes_back_with_its_path():
    fit = TableFitness({0: 0.3, 10: 0.35, 90: 0.2, 100: 0.8, 180: 0.1, 170: 0.15})
    cfg = _cfg(select="fitness", fallback="search")
    first = first_path_answer(*_path(0, 10), fit, cfg, 1)
    seeds = [_path(90, 100), _path(180, 170)]
    ans = answer_after_search(first, seeds, fit, cfg)
    assert ans.chosen == "search pass 1" and ans.own == 1
    assert np.allclose(ans.out["transform"], _turn(100))
    assert [n for n, _ in ans.candidates] == ["first prior", "first pass 1", "search", "search pass 1",
                                             "search seed 2", "search seed 2 pass 1"]
    assert ans.paths == [0, 0, 1, 1, 2, 2] and len(ans.irs) == len(ans.scores) == 6
    # nothing better found: the first answer stays
    none_better = answer_after_search(first, [_path(180, 170)], fit, cfg)
    assert none_better.chosen == "first pass 1" and none_better.own == 0
