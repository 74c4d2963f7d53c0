"""How far to trust an estimate, from the clouds alone (NumPy, outside jit).

    fit = AlignmentFitness(target, source)        # a KD-tree of the target, built once
    fit(transform)                                # fraction of source points on the target surface

    confidence_score(weights, fitness, margin, inlier_ratio)   # P(right), weights from fit_confidence

`fitness` is the fraction of (up to `max_points`) source points whose nearest target point lies
within `radius` once moved by the estimate: about the overlap ratio for a right estimate, less for
a wrong one. `radius` defaults to 1.5x the larger median point spacing of the two clouds.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.io import median_spacing
from psreg_jax.metrics import rotation_error_deg


class AlignmentFitness:
    def __init__(self, target: np.ndarray, source: np.ndarray, radius: float | None = None,
                 max_points: int = 4096, seed: int = 0):

        target, source = np.asarray(target, np.float64), np.asarray(source, np.float64)
        if radius is None:
            radius = 1.5 * max(median_spacing(target), median_spacing(source))
        self.radius = float(radius)
        rng = np.random.default_rng(seed)
        self.source = source if len(source) <= max_points else source[rng.choice(len(source), max_points, replace=False)]
        self.tree = cKDTree(target)

    def __call__(self, transform: np.ndarray) -> float:
        t = np.asarray(transform, np.float64)
        moved = self.source @ t[:3, :3].T + t[:3, 3]
        d = self.tree.query(moved, k=1, distance_upper_bound=self.radius)[0]
        return float(np.mean(np.isfinite(d)))


def select_by_fitness(candidates: list[tuple[str, np.ndarray]], fitness: AlignmentFitness,
                      tie: float = 0.0) -> tuple[int, list[float]]:
    """Index of the candidate (name, transform) with the highest fitness (ties: the later one), and
    every candidate's fitness. tie > 0: of the candidates within `tie` of the best fitness, the one
    that turns the source least (a symmetric shape fits several poses equally; the smallest motion
    is the likelier one for clouds that were roughly aligned to begin with)."""
    scores = [fitness(t) for _, t in candidates]
    best = max(range(len(candidates)), key=lambda i: (scores[i], i))
    if tie > 0:
        pool = [i for i in range(len(candidates)) if scores[i] >= scores[best] - tie]
        best = min(pool, key=lambda i: (rotation_error_deg(candidates[i][1][:3, :3], np.eye(3)), -i))
    return best, scores


def select_after_search(candidates: list[tuple[str, np.ndarray]], fitness, num_first: int, first_fit: float,
                        gain: float = 0.0, tie: float = 0.0) -> tuple[int, list[float]]:
    """After a pose search: candidates = the first path's num_first estimates, then the search's.
    The fittest (select_by_fitness), except that a search estimate replaces the first ones only
    when its fitness beats the first path's answer (first_fit) by at least `gain`: within 45
    degrees a flip of a symmetric shape often fits a little better than the truth. Returns
    (index, every candidate's fitness)."""
    best, scores = select_by_fitness(candidates, fitness, tie)
    if best >= num_first and scores[best] < first_fit + gain:
        best = max(range(num_first), key=lambda i: (scores[i], i))
    return best, scores


def select_after_search_by_confidence(candidates: list[tuple[str, np.ndarray]], scores: list[float],
                                      inlier_ratios: list[float], num_first: int, first_confidence: float,
                                      weights) -> tuple[int | None, list[float]]:
    """After a pose search, by confidence: candidates = the first path's num_first estimates, then the
    search's, with their fitness `scores` and `inlier_ratios`. Index of the search estimate with the
    highest confidence (its margin over every candidate) when that beats the first answer's
    `first_confidence`, else None (the first answer stays); and every search estimate's confidence."""
    confs = [confidence_score(weights, scores[i], fitness_margin(candidates, scores, i), inlier_ratios[i])
             for i in range(num_first, len(candidates))]
    if not confs:
        return None, confs
    k = max(range(len(confs)), key=lambda j: (confs[j], j))
    return (num_first + k if confs[k] > first_confidence else None), confs


def select_after_search_by_agreement(candidates: list[tuple[str, np.ndarray]], scores: list[float],
                                     inlier_ratios: list[float], paths: list[int], first_confidence: float,
                                     weights) -> tuple[int | None, float]:
    """After a pose search that ran the passes from several seeds: candidates (name, transform) with
    their fitness `scores`, `inlier_ratios` (under their own path's correspondences) and `paths`
    (0: the first path's, j > 0: the j-th seed's). The search estimate its path's correspondences
    agree with most (ties: the later one): unlike the fitness or a margin, that tells the right seed
    of a symmetric shape from its flips, whose matches rarely agree. It replaces the first answer only
    when it is more confident than `first_confidence` (its margin over the first path's estimates and
    its own path's). Returns (its index or None, its confidence)."""
    search = [i for i, j in enumerate(paths) if j > 0]
    if not search:
        return None, float("nan")
    k = max(search, key=lambda i: (inlier_ratios[i], i))
    near = [i for i, j in enumerate(paths) if j in (0, paths[k])]
    margin = fitness_margin([candidates[i] for i in near], [scores[i] for i in near], near.index(k))
    conf = confidence_score(weights, scores[k], margin, inlier_ratios[k])
    return (k if conf > first_confidence else None), conf


DISTINCT_DEG = 30.0


def fitness_margin(candidates: list[tuple[str, np.ndarray]], scores: list[float], best: int,
                   distinct_deg: float = DISTINCT_DEG) -> float:
    """How much better the chosen candidate fits than the best one that is a different pose (its
    rotation more than distinct_deg away): near 0 for a symmetric or ambiguous shape, where another
    pose fits as well; the chosen fitness itself when no candidate disagrees."""
    r_best = candidates[best][1][:3, :3]
    far = [s for (_, t), s in zip(candidates, scores) if rotation_error_deg(t[:3, :3], r_best) > distinct_deg]
    return float(scores[best] - max(far, default=0.0))


CONFIDENCE_FEATURES = ("fitness", "margin", "inlier_ratio")


def confidence_score(weights, fitness: float, margin: float, inlier_ratio: float) -> float:
    """sigmoid(w0 + w1 fitness + w2 margin + w3 inlier_ratio): the probability that an estimate is
    right, for weights fitted on validation pairs (`fit_confidence`); NaN for no weights."""
    if len(weights) == 0:
        return float("nan")
    x = np.array([1.0, fitness, margin, inlier_ratio], np.float64)
    if not np.all(np.isfinite(x)):
        return float("nan")
    return float(1.0 / (1.0 + np.exp(-float(np.dot(np.asarray(weights, np.float64), x)))))


def fit_confidence(features: np.ndarray, right: np.ndarray, l2: float = 1e-2, steps: int = 50) -> np.ndarray:
    """Logistic regression (Newton's method, an L2 penalty on the weights but not the bias) of
    `right` [N] (bool) on `features` [N, 3] (CONFIDENCE_FEATURES): the 4 weights of confidence_score."""
    x = np.asarray(features, np.float64)
    y = np.asarray(right, np.float64)
    if x.ndim != 2 or x.shape[1] != len(CONFIDENCE_FEATURES) or len(x) != len(y):
        raise ValueError(f"fit_confidence: features [N, {len(CONFIDENCE_FEATURES)}] and N labels, got "
                         f"{x.shape} and {y.shape}")
    if len(np.unique(y)) < 2:
        raise ValueError("fit_confidence: the pairs need both right and wrong estimates")
    x = np.concatenate([np.ones((len(x), 1)), x], axis=1)
    w, penalty = np.zeros(x.shape[1]), np.diag([0.0] + [l2] * (x.shape[1] - 1)) * len(x)
    for _ in range(steps):
        p = 1.0 / (1.0 + np.exp(-x @ w))
        grad = x.T @ (p - y) + penalty @ w
        hess = (x * (p * (1 - p))[:, None]).T @ x + penalty + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    return w
