"""Register your own clouds: `psreg_jax.register(source, target)` and the reusable `Registrar`.

    result = psreg_jax.register("a.ply", "b.ply")                  # model, unit and voxel chosen
    result = psreg_jax.register(a, b, model="scans")               # a shipped model, by name
    result.transform                                               # [4, 4], maps source onto target
    result.setup, result.fitness, result.valid                     # what ran, how well it fits

Inputs are NumPy [N, 3] arrays or file paths (.ply .pcd .xyz .npy .pth). The work outside `jit`
(pyramid, neighbours, priors) runs in NumPy; the model runs through the cached jitted
`registration_fn`, one compile per padded bucket, so a second call of the same size is fast.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
import warnings
from typing import Any

import jax
import numpy as np

from psreg_jax.checkpoints import CheckpointError, check_compatible, load_model
from psreg_jax.config import Config, apply_overrides, translate
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.io import PointCloudError, check_points, load_points, scale_warning
from psreg_jax.metrics import inlier_ratio
from psreg_jax.priors.encode import prior_arrays
from psreg_jax.priors.sources import ModelPrior, make_prior_source
from psreg_jax.registration.confidence import AlignmentFitness, confidence_score, fitness_margin
from psreg_jax.registration.inference import init_variables, iterative_registration_batch, register_batch
from psreg_jax.registration.input_setup import choose_input_setup, choose_model
from psreg_jax.registration.pose_search import estimate_many, pose_search, pose_search_seeds
from psreg_jax.registration.routing import plot_experts
from psreg_jax.registration.selection import Answer, answer_after_search, first_path_answer, needs_search
from psreg_jax.registration.shipped import DEFAULT_MODEL, SHIPPED_MODELS, domain_warning, shipped_model, shipped_model_path
from psreg_jax.transforms import apply_transform_np

# the most points per cloud a registration runs on: the padded pyramid and the model's memory grow
# with it (a 3DMatch fragment at 2.5 cm holds 15k-60k points)
MAX_INPUT_POINTS = 500_000


@dataclasses.dataclass
class Registration:
    """What a registration returns. transform maps the source onto the target (4x4)."""
    transform: np.ndarray
    valid: bool  # enough correspondences for LGR, and fitness / margin / confidence above the config's minima
    inlier_ratio: float  # correspondences within acceptance_radius under `transform`
    target_points: np.ndarray  # [C, 3] correspondences, target side
    source_points: np.ndarray  # [C, 3]
    scores: np.ndarray  # [C]
    prior_transform: np.ndarray | None
    iterations: int
    timings: dict[str, float]
    fitness: float = float("nan")  # fraction of source points on the target surface under `transform`
    chosen: str = ""  # which estimate `transform` is: "pass k", "prior" (prior.select = fitness), "model"
    # the fitness minus that of the fittest other estimate that is a different pose (> 30 deg away), of
    # the first path's and (a search estimate) its seed path's; near 0 when another pose fits as well (a
    # symmetric shape); the fitness itself when none is
    margin: float = float("nan")
    setup: Any = None  # psreg_jax.registration.input_setup.InputSetup: the model, unit and voxel chosen (register())
    # the probability that the estimate is right, from fitness, margin and inlier ratio (weights
    # calibrated on validation pairs: eval.confidence_weights); NaN for a model without them
    confidence: float = float("nan")
    # every estimate considered: (name, [4, 4], fitness, inlier ratio of its path's correspondences)
    candidates: tuple = ()
    # the first path's answer before any pose search: fitness, margin (over the first path's
    # estimates), inlier_ratio, confidence; None for a model without prior
    first_answer: dict | None = None

    def to_json(self) -> dict[str, Any]:
        return {"transform": self.transform.tolist(), "valid": bool(self.valid),
                "inlier_ratio": float(self.inlier_ratio), "num_correspondences": int(len(self.scores)),
                "prior_transform": None if self.prior_transform is None else self.prior_transform.tolist(),
                "iterations": self.iterations, "timings_s": self.timings, "fitness": float(self.fitness),
                "chosen": self.chosen, "margin": float(self.margin), "confidence": float(self.confidence),
                "candidates": [{"name": c[0], "fitness": c[2], "inlier_ratio": c[3]} for c in self.candidates],
                "setup": None if self.setup is None else self.setup.to_json()}


def expected_variables(cfg: Config):
    """The variable tree (shapes only, `jax.eval_shape`) of the model a typed config describes."""


    ref, src, _ = fragment_pair(1200, seed=0)
    scale = cfg.pyramid.init_voxel_size / 0.025  # a room corner at the model's resolution
    pair = build_pair_pyramid(ref * scale, src * scale, cfg.pyramid)
    priors = [prior_arrays(pair, np.eye(4), cfg.prior)] if cfg.model.needs_prior else None
    batch = collate_pairs([pair], cfg.bucket, priors=priors)
    return jax.eval_shape(lambda: init_variables(cfg.model, batch))


class Registrar:
    """A model with its config, ready to register pairs (compiled functions cached per bucket).

    config: the surface ConfigDict (as stored with the weights) or a typed `Config`."""
    def __init__(self, variables, config, info: dict | None = None):
        self.variables, self.info = variables, info or {}
        self.config = translate(config)
        self._prior_sources: dict = {}

    @classmethod
    def load(cls, checkpoint: str | pathlib.Path | None = None, model: str | None = None) -> "Registrar":
        """From a workdir or an export file, or a shipped model by name (`psreg_jax.registration.shipped`);
        neither = the default shipped model ('objects')."""
        if checkpoint is not None and model is not None:
            raise ValueError(f"give a checkpoint or a shipped model name, not both (model={model!r}, "
                             f"checkpoint={str(checkpoint)!r})")
        if checkpoint is None:
            model = model or DEFAULT_MODEL
            path = shipped_model_path(model)
        else:
            path = pathlib.Path(checkpoint)
            if not path.exists():
                raise CheckpointError(f"checkpoint not found: {path}")
        variables, config, info = load_model(path)
        if model is not None:
            info["model"] = model
            inference = shipped_model(model).inference
            if inference:  # how the package runs this model, over the config stored with it

                config = apply_overrides(translate(config).surface(), inference)
                info["inference"] = list(inference)
        reg = cls(variables, config, info)
        reg.check()
        return reg

    def with_config(self, config) -> "Registrar":
        """The same weights under another config of the same model (an evaluation's priors, passes,
        buckets): CheckpointError if its architecture differs."""
        cfg = translate(config)
        if cfg.model.network() != self.config.model.network():
            raise CheckpointError(f"{self.info.get('source', 'this model')} holds a model of another configuration "
                                  f"than {cfg.name!r}")
        if cfg == self.config:
            return self
        return Registrar(self.variables, cfg, dict(self.info))

    def domain_warnings(self, clouds: dict[str, np.ndarray]) -> list[str]:
        """Warnings for clouds ({what: [N, 3]}) outside the training domain of a shipped model (by
        its measured radius / spacing, naming the model that fits); for other checkpoints, when the
        spacing is far from the model's voxel size."""
        name = self.info.get("model")
        out = []
        for what, pts in clouds.items():
            w = domain_warning(pts, name, what) if name else scale_warning(
                pts, self.config.pyramid.init_voxel_size, what)
            if w:
                out.append(w)
        return out

    def check(self) -> None:
        """Raise CheckpointError if the weights do not fit the config's architecture."""
        expected = expected_variables(self.config)
        check_compatible({"params": self.variables["params"]}, {"params": expected["params"]},
                         f"checkpoint {self.info.get('source', '')}")

    def prior_source(self, prior):
        """A callable (ref, src, **info) -> [4, 4] for a prior given by name, array or callable
        (None = the config's prior.eval_source); named sources are built once."""
        prior = self.config.prior.eval_source if prior is None else prior
        if not isinstance(prior, str):
            return make_prior_source(prior, self.config, load_prior_model)
        if prior not in self._prior_sources:
            self._prior_sources[prior] = make_prior_source(prior, self.config, load_prior_model)
        return self._prior_sources[prior]

    def register_arrays(self, target: np.ndarray, source: np.ndarray, prior=None, iterations: int | None = None,
                        **prior_info) -> Registration:
        """Register source [M, 3] onto target [N, 3] (both float, metres for 3DMatch-scale models)."""
        cfg = self.config
        timings = {}
        t0 = time.perf_counter()
        target, source = check_points(target, "target"), check_points(source, "source")
        for what, cloud in (("target", target), ("source", source)):
            if len(cloud) > MAX_INPUT_POINTS:

                raise PointCloudError(f"{what}: {len(cloud):,} points, more than the {MAX_INPUT_POINTS:,} a registration "
                                      f"runs on; thin it first (the CLI's --voxel-size / --max-points, or "
                                      f"psreg_jax.geometry.grid.grid_subsample)")
        timings["preprocess"] = 0.0
        prior_transform, n, answer = None, 1, None
        fitness = AlignmentFitness(target, source)
        if cfg.model.needs_prior:
            t1 = time.perf_counter()
            prior_transform = np.asarray(self.prior_source(prior)(target, source, **prior_info), np.float64)
            timings["prior"] = time.perf_counter() - t1
            n = iterations or cfg.prior.iterations
            t1 = time.perf_counter()
            answer = first_path_answer(*self._prior_guided(target, source, [prior_transform], n, cfg.prior.canonical,
                                                           timings)[0], fitness, cfg, n)
            if needs_search(answer, cfg.prior):
                t2 = time.perf_counter()
                seeds = pose_search_seeds(self, target, source, fitness, cfg.prior.search_seeds)
                timings["search"] = time.perf_counter() - t2
                paths = self._prior_guided(target, source, seeds, n, True, timings)
                answer = answer_after_search(answer, paths, fitness, cfg)
            out = answer.out
            timings["model"] = time.perf_counter() - t1 - timings.get("search", 0.0) - timings["preprocess"]
        else:
            t1 = time.perf_counter()
            pair = build_pair_pyramid(target, source, cfg.pyramid)
            timings["preprocess"] = time.perf_counter() - t1
            t1 = time.perf_counter()
            res = register_batch(self.variables, collate_pairs([pair], cfg.bucket), cfg.model)
            out = {k: v[0] for k, v in vars(res).items()}
            timings["model"] = time.perf_counter() - t1
        timings["total"] = time.perf_counter() - t0
        m = np.asarray(out["corr_valid"], bool)
        ref_c, src_c = np.asarray(out["ref_corr_points"])[m], np.asarray(out["src_corr_points"])[m]
        t = np.asarray(out["transform"], np.float64)
        ir = inlier_ratio(ref_c, src_c, t, cfg.model.acceptance_radius)
        fit = fitness(t)
        # the margin over a different pose: of the first path's estimates and those of the path the
        # answer came from (what the confidence was fitted on; other seeds' flips would make every
        # answer of a symmetric shape ambiguous)
        a = answer or Answer(out, "model", [], [], [], [], None)
        near = [i for i, j in enumerate(a.paths) if j in (0, a.own)]
        margin = fitness_margin([*(a.candidates[i] for i in near), ("returned", t)],
                                [*(a.scores[i] for i in near), fit], len(near))
        conf = confidence_score(cfg.eval.confidence_weights, fit, margin, ir)
        valid = (bool(out["valid"]) and fit >= cfg.eval.min_fitness and not margin < cfg.eval.min_margin
                 and not conf < cfg.eval.min_confidence)
        return Registration(t, valid, ir, ref_c, src_c, np.asarray(out["corr_scores"])[m], prior_transform, n,
                            timings, fitness=fit, chosen=a.chosen, margin=margin, confidence=conf,
                            candidates=tuple((name, np.asarray(ct, np.float64), float(sc), float(ci))
                                             for (name, ct), sc, ci in zip(a.candidates, a.scores, a.irs)),
                            first_answer=a.first)

    def _prior_guided(self, target, source, priors, n, canonical, timings):
        """n prior-guided passes from each of priors [4, 4], in one batch: per prior, (the last pass's
        outputs in the input frame, candidates [(name, transform)]: the prior, then every valid pass).
        canonical: the model runs on the source moved by the prior, under an identity prior, and the
        estimates are composed back."""
        cfg = self.config
        t1 = time.perf_counter()
        frames = [t if canonical else np.eye(4) for t in priors]
        pairs = [build_pair_pyramid(target, apply_transform_np(source, f) if canonical else source, cfg.pyramid)
                 for f in frames]
        timings["preprocess"] = timings.get("preprocess", 0.0) + time.perf_counter() - t1
        net_priors = [np.eye(4) if canonical else t for t in priors]
        runs = iterative_registration_batch(self.variables, cfg.model, pairs, net_priors, cfg.prior, cfg.bucket, n,
                                            batch_size=1 if len(priors) == 1 else cfg.prior.search_seeds)
        paths = []
        for prior, frame, passes in zip(priors, frames, runs):
            out = dict(passes[-1])
            out["transform"] = np.asarray(out["transform"], np.float64) @ frame
            out["src_corr_points"] = apply_transform_np(np.asarray(out["src_corr_points"], np.float64),
                                                        np.linalg.inv(frame))
            candidates = [("prior", prior)] + [(f"pass {i + 1}", np.asarray(p["transform"], np.float64) @ frame)
                                               for i, p in enumerate(passes) if p["valid"]]
            paths.append((out, candidates))
        return paths

    def pose_search(self, target: np.ndarray, source: np.ndarray, fitness=None) -> np.ndarray:
        """[4, 4]: the fittest of FPFH + RANSAC and the prior model over turned sources (`pose_search.pose_search`)."""
        return pose_search(self, target, source, fitness)

    def estimate_many(self, target: np.ndarray, sources: list[np.ndarray], batch_size: int = 8) -> list[np.ndarray]:
        """[4, 4] estimates of a model without prior for several sources onto one target, batched
        (`pose_search.estimate_many`)."""
        return estimate_many(self.variables, self.config, target, sources, batch_size)

    def register_with_setup(self, target: np.ndarray, source: np.ndarray, setup, prior=None,
                            iterations: int | None = None) -> Registration:
        """Register clouds in input units through an `InputSetup` (unit, normalisation, voxel):
        the result's transform, correspondences and prior are in input units."""
        if isinstance(prior, np.ndarray):  # a given prior is in input units
            prior = setup.transform_to_model(np.asarray(prior, np.float64))
        t0 = time.perf_counter()
        tgt, src = setup.to_model(target), setup.to_model(source)
        prep = time.perf_counter() - t0
        res = self.register_arrays(tgt, src, prior=prior, iterations=iterations)
        res.transform = setup.transform_to_input(res.transform)
        res.target_points, res.source_points = setup.points_to_input(res.target_points), setup.points_to_input(
            res.source_points)
        if res.prior_transform is not None:
            res.prior_transform = setup.transform_to_input(res.prior_transform)
        res.timings["setup"] = prep
        res.timings["total"] += prep
        res.setup = setup
        return res

    def plot_experts(self, path, target: np.ndarray, source: np.ndarray, prior_transform=None,
                     transform=None, layer: int = 0) -> pathlib.Path:
        """PNG of both clouds' superpoints coloured by their expert in PSMoE layer `layer`
        (`routing.plot_experts`)."""
        return plot_experts(self.variables, self.config, path, target, source, prior_transform, transform, layer)


_CACHE: dict[str, Registrar] = {}


def load_prior_model(checkpoint) -> ModelPrior:
    """A prior model (one without a prior of its own) from a workdir, an export file or a shipped
    model's name (e.g. 'objects_geotransformer'), as a prior source."""
    if str(checkpoint) in SHIPPED_MODELS:
        return ModelPrior(Registrar.load(model=str(checkpoint)))
    return ModelPrior(Registrar.load(checkpoint))


def _domain_warnings(reg: Registrar, source: np.ndarray, target: np.ndarray) -> None:

    for w in reg.domain_warnings({"source": source, "target": target}):
        warnings.warn(w, UserWarning, stacklevel=3)


POSES = {"any": "search", "near": "none"}  # pose= -> prior.fallback


def with_pose(reg: Registrar, pose: str | None) -> Registrar:
    """The registrar for clouds in any pose (a pose search when the first estimate is weak) or near the
    right pose (the ModelNet protocol's 45 degrees: no search); None: as configured."""
    if pose is None:
        return reg
    if pose not in POSES:
        raise ValueError(f"pose {pose!r}: give 'any' (clouds in any pose) or 'near' (within ~45 degrees)")
    p = reg.config.prior
    if not reg.config.model.needs_prior or p.fallback == POSES[pose]:
        return reg
    return reg.with_config(dataclasses.replace(reg.config, prior=dataclasses.replace(p, fallback=POSES[pose])))


def register(source, target, *, model: str | None = None, checkpoint=None, params=None, config=None,
             prior=None, iterations: int | None = None, scale_check: bool = True, unit: str | None = None,
             voxel_size: float | None = None, normalize: bool = False, pose: str | None = None) -> Registration:
    """Register `source` onto `target` (arrays [N, 3] or file paths); returns a `Registration`
    whose transform, correspondences and prior are in the input's units.

    Without a model, checkpoint or params the model is chosen from the clouds
    (`psreg_jax.registration.input_setup`): an object in the unit sphere goes to 'objects', anything larger is a
    scan for 'scans', its unit (m / cm / mm) inferred from the extent and the cloud voxelised at the
    model's voxel (coarser for a room-sized scan); `result.setup` says what was chosen.
    model: a shipped model by name, 'objects' (real CAD shapes in the unit sphere) or 'scans'
    (fragments in metres, 2.5 cm voxels); see `psreg_jax.registration.shipped`.
    checkpoint: a training workdir or an export file instead (3DMatch: trained or converted weights).
    params/config: in-memory variables and their config (surface ConfigDict or typed Config)
    instead of a checkpoint.
    unit: 'm' | 'cm' | 'mm', the scan's unit (default: inferred for the shipped scan model).
    voxel_size: voxelise both clouds at this size first, in the model's units.
    normalize: an object in any unit: move the pair into the unit sphere for the model.
    scale_check: warn (`warnings.warn`) when a cloud is outside the shipped model's training domain.
    prior: 'model' (the config's prior model) | 'fpfh' | 'identity' | a [4, 4] array in input units
    (default: the config's prior.eval_source; for 'objects' its first model, 'objects_geotransformer').
    iterations: prior-guided passes (default: the config's prior.iterations).
    pose: 'any' searches the pose when the first estimate is not confident (the shipped object model's
    default: clouds in any pose), 'near' does not (faster; the ModelNet protocol's pairs within 45 degrees).
    The result's fitness / margin / valid say how far to trust it (`psreg_jax.registration.confidence`).
    """


    src = load_points(source, "source") if not isinstance(source, np.ndarray) else source
    tgt = load_points(target, "target") if not isinstance(target, np.ndarray) else target
    src, tgt = check_points(src, "source"), check_points(tgt, "target")
    if params is not None:
        if config is None:
            raise ValueError("params given without their config")
        if model is not None or checkpoint is not None:
            raise ValueError("params given together with a model name or checkpoint: give one of them")
        reg = with_pose(Registrar(params if "params" in params else {"params": params}, config), pose)
    else:
        if checkpoint is None and model is None:
            model = choose_model(src, tgt, unit=unit, normalize=normalize)
        reg = load_registrar(checkpoint, model, pose)
    shipped = "model" in reg.info
    setup = choose_input_setup(src, tgt, model=reg.info.get("model", "checkpoint"),
                               model_voxel=input_voxel(reg), unit=unit, voxel_size=voxel_size,
                               normalize=normalize, infer=shipped)
    for note in setup.notes:
        warnings.warn(note, UserWarning, stacklevel=2)
    if scale_check and shipped:
        _domain_warnings(reg, setup.to_model(src), setup.to_model(tgt))
    return reg.register_with_setup(tgt, src, setup, prior=prior, iterations=iterations)


def input_voxel(reg: Registrar) -> float | None:
    """The voxel a model's inputs are expected at (its units): the shipped entry's, else the config's
    stage-0 voxel."""
    name = reg.info.get("model")
    if name in SHIPPED_MODELS:
        return SHIPPED_MODELS[name].input_voxel
    return reg.config.pyramid.init_voxel_size


def load_registrar(checkpoint=None, model: str | None = None, pose: str | None = None) -> Registrar:
    """`Registrar.load` (then `with_pose`), cached per (model, checkpoint, pose) for the process."""
    key = f"{model}|{checkpoint}"
    if key not in _CACHE:
        _CACHE[key] = Registrar.load(checkpoint, model=model)
    if pose is None:
        return _CACHE[key]
    if f"{key}|{pose}" not in _CACHE:
        _CACHE[f"{key}|{pose}"] = with_pose(_CACHE[key], pose)
    return _CACHE[f"{key}|{pose}"]
