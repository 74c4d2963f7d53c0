"""Register your own clouds: `psreg_jax.register(source, target)` and the reusable `Registrar`.

    result = psreg_jax.register("a.ply", "b.ply")                  # the shipped object model
    result = psreg_jax.register(a, b, model="scans")               # another shipped model, by name
    result.transform                                               # [4, 4], maps source onto target

Inputs are NumPy [N, 3] arrays or file paths (.ply .pcd .xyz .npy .pth). The work outside `jit`
(pyramid, neighbours, priors) runs in NumPy; the model runs through the cached jitted
`registration_fn`, one compile per padded bucket, so a second call of the same size is fast.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import numpy as np

from psreg_jax.checkpoints import CheckpointError, check_compatible, load_model
from psreg_jax.config import Config, translate
from psreg_jax.metrics import inlier_ratio
from psreg_jax.priors.sources import make_prior_source

# the most points per cloud a registration runs on: the padded pyramid and the model's memory grow
# with it (a 3DMatch fragment at 2.5 cm holds 15k-60k points)
MAX_INPUT_POINTS = 500_000


@dataclasses.dataclass
class Registration:
    """What a registration returns. transform maps the source onto the target (4x4)."""

    transform: np.ndarray
    valid: bool  # the model found enough correspondences for LGR
    inlier_ratio: float  # correspondences within acceptance_radius under `transform`
    target_points: np.ndarray  # [C, 3] correspondences, target side
    source_points: np.ndarray  # [C, 3]
    scores: np.ndarray  # [C]
    prior_transform: np.ndarray | None
    iterations: int
    timings: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        return {"transform": self.transform.tolist(), "valid": bool(self.valid),
                "inlier_ratio": float(self.inlier_ratio), "num_correspondences": int(len(self.scores)),
                "prior_transform": None if self.prior_transform is None else self.prior_transform.tolist(),
                "iterations": self.iterations, "timings_s": self.timings}


def expected_variables(cfg: Config):
    """The variable tree (shapes only, `jax.eval_shape`) of the model a typed config describes."""
    import jax

    from psreg_jax.data.synthetic import fragment_pair
    from psreg_jax.geometry import build_pair_pyramid, collate_pairs
    from psreg_jax.inference import init_variables
    from psreg_jax.priors.encode import prior_arrays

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
        """From a workdir or an export file, or a shipped model by name (`psreg_jax.shipped`);
        neither = the default shipped model ('objects')."""
        from psreg_jax.shipped import DEFAULT_MODEL, shipped_model_path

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
        from psreg_jax.io import scale_warning
        from psreg_jax.shipped import domain_warning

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
            return make_prior_source(prior, self.config)
        if prior not in self._prior_sources:
            self._prior_sources[prior] = make_prior_source(prior, self.config)
        return self._prior_sources[prior]

    def register_arrays(self, target: np.ndarray, source: np.ndarray, prior=None, iterations: int | None = None,
                        **prior_info) -> Registration:
        """Register source [M, 3] onto target [N, 3] (both float, metres for 3DMatch-scale models)."""
        from psreg_jax.geometry import build_pair_pyramid, collate_pairs
        from psreg_jax.inference import register_batch
        from psreg_jax.priors.sources import iterative_registration

        from psreg_jax.io import check_points

        cfg = self.config
        timings = {}
        t0 = time.perf_counter()
        target, source = check_points(target, "target"), check_points(source, "source")
        for what, cloud in (("target", target), ("source", source)):
            if len(cloud) > MAX_INPUT_POINTS:
                from psreg_jax.io import PointCloudError

                raise PointCloudError(f"{what}: {len(cloud):,} points, more than the {MAX_INPUT_POINTS:,} a registration "
                                      f"runs on; thin it first (the CLI's --voxel-size / --max-points, or "
                                      f"psreg_jax.geometry.grid.grid_subsample)")
        pair = build_pair_pyramid(target, source, cfg.pyramid)
        timings["preprocess"] = time.perf_counter() - t0
        prior_t, n = None, 1
        t1 = time.perf_counter()
        if cfg.model.needs_prior:
            prior_t = np.asarray(self.prior_source(prior)(target, source, **prior_info), np.float64)
            timings["prior"] = time.perf_counter() - t1
            n = iterations or cfg.prior.iterations
            t1 = time.perf_counter()
            out = iterative_registration(self.variables, cfg.model, pair, prior_t, cfg.prior, cfg.bucket, n)[-1]
        else:
            res = register_batch(self.variables, collate_pairs([pair], cfg.bucket), cfg.model)
            out = {k: v[0] for k, v in vars(res).items()}
        timings["model"] = time.perf_counter() - t1
        timings["total"] = time.perf_counter() - t0
        m = np.asarray(out["corr_valid"], bool)
        ref_c, src_c = np.asarray(out["ref_corr_points"])[m], np.asarray(out["src_corr_points"])[m]
        t = np.asarray(out["transform"], np.float64)
        ir = inlier_ratio(ref_c, src_c, t, cfg.model.acceptance_radius)
        return Registration(t, bool(out["valid"]), ir, ref_c, src_c, np.asarray(out["corr_scores"])[m],
                            prior_t, n, timings)

    def plot_experts(self, path, target: np.ndarray, source: np.ndarray, prior_transform=None,
                     transform=None, layer: int = 0) -> pathlib.Path:
        """PNG of the superpoints of both clouds coloured by their expert in PSMoE layer `layer`
        (source moved by `transform`), from one forward pass under `prior_transform`."""
        import jax

        from psreg_jax.geometry import build_pair_pyramid, collate_pairs
        from psreg_jax.inference import forward_pair
        from psreg_jax.priors.encode import prior_arrays
        from psreg_jax.routing import moe_layer_metrics, plot_expert_assignment

        cfg = self.config
        if not cfg.model.moe.enabled:
            raise ValueError("this model has no PSMoE layers (model.moe = 'none'): no expert picture")
        pair = build_pair_pyramid(target, source, cfg.pyramid)
        prior = np.eye(4) if prior_transform is None else np.asarray(prior_transform, np.float64)
        priors = [prior_arrays(pair, prior, cfg.prior)] if cfg.model.needs_prior else None
        single = collate_pairs([pair], cfg.bucket, priors=priors).pair(0)
        out = jax.jit(lambda v, b: forward_pair(v, b, cfg.model)["moe"])(self.variables, single)
        layers = moe_layer_metrics(out)
        name = sorted(layers)[layer]
        plot_expert_assignment(path, pair.ref.points[-1], pair.src.points[-1], layers[name]["expert_index"],
                               single.pyramid.points[-1].shape[1], transform=transform,
                               title=f"experts of PSMoE layer {name}")
        return pathlib.Path(path)


_CACHE: dict[str, Registrar] = {}


def _domain_warnings(reg: Registrar, source: np.ndarray, target: np.ndarray) -> None:
    import warnings

    for w in reg.domain_warnings({"source": source, "target": target}):
        warnings.warn(w, UserWarning, stacklevel=3)


def register(source, target, *, model: str | None = None, checkpoint=None, params=None, config=None,
             prior=None, iterations: int | None = None, scale_check: bool = True) -> Registration:
    """Register `source` onto `target` (arrays [N, 3] or file paths); returns a `Registration`.

    model: a shipped model by name, 'objects' (the default: real CAD shapes in the unit sphere) or
    'scans' (fragments in metres, 2.5 cm voxels); see `psreg_jax.shipped`.
    checkpoint: a training workdir or an export file instead (3DMatch: trained or converted weights).
    params/config: in-memory variables and their config (surface ConfigDict or typed Config)
    instead of a checkpoint.
    scale_check: warn (`warnings.warn`) when a cloud is outside the shipped model's training domain.
    prior: 'model' (the config's prior model) | 'fpfh' | 'identity' | a [4, 4] array (default: the
    config's prior.eval_source; for 'objects' its first model, 'objects_geotransformer').
    iterations: prior-guided passes (default: the config's prior.iterations).
    """
    from psreg_jax.io import load_points

    if params is not None:
        if config is None:
            raise ValueError("params given without their config")
        if model is not None or checkpoint is not None:
            raise ValueError("params given together with a model name or checkpoint: give one of them")
        reg = Registrar(params if "params" in params else {"params": params}, config)
    else:
        key = f"{model}|{checkpoint}"
        if key not in _CACHE:
            _CACHE[key] = Registrar.load(checkpoint, model=model)
        reg = _CACHE[key]
    src = load_points(source, "source") if not isinstance(source, np.ndarray) else source
    tgt = load_points(target, "target") if not isinstance(target, np.ndarray) else target
    from psreg_jax.io import check_points

    src, tgt = check_points(src, "source"), check_points(tgt, "target")
    if scale_check and "model" in reg.info:
        _domain_warnings(reg, src, tgt)
    return reg.register_arrays(tgt, src, prior=prior, iterations=iterations)
