"""Configuration: ml-collections files are the user surface, translated once into a typed `Config`.

    c = load_config_file("configs/demo.py")      # ml_collections.ConfigDict (what files build)
    apply_overrides(c, ["model.num_experts=16"])  # what --config.model.num_experts=16 does
    cfg = translate(c)                            # frozen, validated psreg_jax.config.Config

Every number has one home, the typed dataclass that uses it (`PyramidConfig`, `ModelConfig`,
`MoEConfig`, `PriorConfig`, and the sections below); `base_config()` is generated from their
defaults, so a default is written once. The surface keeps the flat names users type
(`model.num_experts`, `model.moe`, ...); the geometry the model shares with the pyramid is set in
`pyramid.*` only, and `model.num_stages / fine_stage / init_radius / num_points_in_patch` are
aliases kept for old configs and exports (they must agree with `pyramid.*`).
A bad value, an unknown key or a missing file raises `ConfigError` naming it.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import enum
import importlib.util
import inspect
import json
import pathlib
import types
import typing

import ml_collections
from ml_collections import config_dict

from psreg_jax import checks
from psreg_jax.checks import ConfigError
from psreg_jax.geometry.pyramid import BucketRule, PyramidConfig
from psreg_jax.model.config import Dispatcher, ModelConfig, MoEConfig, Router
from psreg_jax.priors.encode import PriorConfig

DATASETS = ("3dmatch", "modelnet", "packaged_objects", "packaged_scans", "rooms", "synthetic")
SCAN_DATASETS = ("3dmatch", "packaged_scans", "rooms")  # the 3DMatch layout
OBJECT_DATASETS = ("modelnet", "packaged_objects")


def train_mix_shares(entries) -> list[tuple[str, float]]:
    """data.train_mix ("packaged_scans:0.3", ...) -> [("packaged_scans", 0.3), ...]; ValueError naming a bad entry."""
    out = []
    for entry in entries:
        name, sep, share = str(entry).partition(":")
        try:
            value = float(share) if sep else float("nan")
        except ValueError:
            value = float("nan")
        if not name or not 0.0 < value < 1.0:
            raise ValueError(f"entry {entry!r} must be 'dataset:share' with 0 < share < 1, e.g. 'packaged_scans:0.3'")
        out.append((name, value))
    if sum(s for _, s in out) >= 1.0:
        raise ValueError(f"the shares sum to {sum(s for _, s in out):g}; they must leave data.dataset a share (sum < 1)")
    return out


@dataclasses.dataclass(frozen=True)
class DataConfig:
    dataset: str = "3dmatch"  # 3dmatch | modelnet | packaged_objects | packaged_scans | rooms | synthetic
    # dataset root: 3DMatch the folder holding data/ and metadata/; ModelNet the
    # modelnet40_ply_hdf5_2048 folder; packaged_*: "" = the fetch cache (python -m psreg_jax.data.fetch)
    root: str = ""
    train_split: str = "train"
    val_split: str = "val"  # periodic validation (train.eval_every)
    eval_splits: tuple[str, ...] = ("3DMatch", "3DLoMatch")
    skip_corrupt: bool = False  # skip unreadable fragments with a counted warning instead of failing
    # ModelNet-style datasets (modelnet, packaged_objects): the registration protocol
    protocol: str = "rpmnet"  # rpmnet (RPM-Net/Predator) | geotransformer
    p_keep: tuple[float, float] = (0.7, 0.7)  # ModelLoNet: (0.5, 0.5)
    # training split only: each pair draws one keep ratio from these, e.g. (0.5, 0.7); () = p_keep
    train_p_keep_choices: tuple[float, ...] = ()
    num_points: int = 717
    rotation_deg: float = 45.0
    # object datasets: modelnet45 (Euler angles up to rotation_deg, the papers' protocol) | so3 (any pose)
    pose: str = "modelnet45"
    point_limit: int = 30000
    # 3DMatch-format training pairs: both clouds cut to a ball of this radius around a random point
    # of their overlap (threedmatch.crop_to_overlap_ball); None = whole fragments
    crop_radius: float | None = None
    # also crop (and point-limit) validation / evaluation pairs (one deterministic draw per pair) for a model whose
    # domain is such crops; gt.info recall stays valid (it scores the transform over the whole overlap)
    crop_eval: bool = False
    # training split only: extra 3DMatch-format datasets at a share of every epoch, each "dataset:share"
    # (their training splits, cut and limited as this dataset is; data.mixed.MixedPairs), e.g. ("packaged_scans:0.3",)
    train_mix: tuple[str, ...] = ()
    synthetic_pairs: int = 64  # dataset = synthetic: number of generated pairs and their size
    synthetic_points: int = 1500
    batch_size: int = 1
    workers: int = 0  # grain worker processes (0: this process prepares the batches)
    # reader threads per process and batches prepared ahead: grain's defaults (16 threads, 500
    # elements) would preprocess hundreds of pairs ahead, contending with the step for the cores
    read_threads: int = 1
    prefetch: int = 2
    augment: bool = True
    rotation: float = 1.0  # GeoTransformer's augmentation_rotation (1 = full range)
    noise: float = 0.005  # uniform noise of this total width on every coordinate
    matching_radius: float = 0.05  # ground-truth node correspondences (spec 3.3)
    max_gt_correspondences: int = 4096
    num_targets: int = 128  # fine-stage training pairs ...
    target_overlap: float = 0.1  # ... drawn among ground-truth pairs with more overlap than this

    def __post_init__(self):
        w = "data."
        checks.choice(w + "dataset", self.dataset, DATASETS)
        checks.choice(w + "protocol", self.protocol, ("rpmnet", "geotransformer"))
        checks.choice(w + "pose", self.pose, ("modelnet45", "so3"))
        if len(self.p_keep) != 2:
            checks.fail(w + "p_keep", self.p_keep, "must be (src, ref) keep ratios")
        for p in self.p_keep:
            checks.number(w + "p_keep", p, lo=0.0, lo_open=True, hi=1.0)
        for p in self.train_p_keep_choices:
            checks.number(w + "train_p_keep_choices", p, lo=0.0, lo_open=True, hi=1.0)
        for name in ("num_points", "point_limit", "synthetic_pairs", "synthetic_points", "batch_size",
                     "max_gt_correspondences", "num_targets"):
            checks.integer_at_least(w + name, getattr(self, name), 1)
        checks.integer_at_least(w + "workers", self.workers, 0)
        checks.integer_at_least(w + "read_threads", self.read_threads, 0)
        checks.integer_at_least(w + "prefetch", self.prefetch, 0)
        checks.number(w + "rotation_deg", self.rotation_deg, lo=0.0, hi=180.0)
        checks.number(w + "rotation", self.rotation, lo=0.0, hi=1.0)
        checks.number(w + "noise", self.noise, lo=0.0)
        checks.positive(w + "matching_radius", self.matching_radius)
        checks.positive(w + "crop_radius", self.crop_radius, optional=True)
        if self.crop_radius is not None and self.dataset not in SCAN_DATASETS:
            checks.fail(w + "crop_radius", self.crop_radius, "applies to 3DMatch-format datasets (3dmatch, "
                        "packaged_scans, rooms); object datasets crop by their protocol")
        checks.fraction(w + "target_overlap", self.target_overlap)
        try:
            mix = train_mix_shares(self.train_mix)
        except ValueError as e:
            checks.fail(w + "train_mix", self.train_mix, str(e))
        for name, _ in mix:
            if name not in SCAN_DATASETS or self.dataset not in SCAN_DATASETS:
                checks.fail(w + "train_mix", self.train_mix, "mixes 3DMatch-format datasets (packaged_scans, rooms) "
                            "into a 3DMatch-format data.dataset")
            if name in (self.dataset, "3dmatch"):
                checks.fail(w + "train_mix", self.train_mix, f"cannot mix in {name!r} (it is data.dataset, or "
                            "needs a data.root of its own)")

    @property
    def kind(self) -> str:
        """objects (ModelNet-style metrics) or scans (3DMatch-style metrics)."""
        return "objects" if self.dataset in OBJECT_DATASETS else "scans"


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    name: str = "adam"  # adam (coupled L2, as the reference) | adamw
    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    schedule: str = "exponential"  # exponential (x decay_rate per epoch) | warmup_cosine (ModelNet)
    decay_rate: float = 0.95  # per epoch
    warmup_steps: int = 10000  # warmup_cosine: linear from warmup_init * lr ...
    warmup_init: float = 0.1
    min_lr_ratio: float = 0.1  # ... then cosine down to min_lr_ratio * lr at train.num_steps
    steps_per_epoch: int | None = None  # None = pairs / batch size
    grad_clip: float | None = None

    def __post_init__(self):
        w = "optim."
        checks.choice(w + "name", self.name, ("adam", "adamw"))
        checks.positive(w + "learning_rate", self.learning_rate)
        checks.number(w + "weight_decay", self.weight_decay, lo=0.0)
        checks.choice(w + "schedule", self.schedule, ("exponential", "warmup_cosine"))
        checks.number(w + "decay_rate", self.decay_rate, lo=0.0, lo_open=True, hi=1.0)
        checks.integer_at_least(w + "warmup_steps", self.warmup_steps, 0)
        checks.fraction(w + "warmup_init", self.warmup_init)
        checks.fraction(w + "min_lr_ratio", self.min_lr_ratio)
        checks.integer_at_least(w + "steps_per_epoch", self.steps_per_epoch, 1, optional=True)
        checks.positive(w + "grad_clip", self.grad_clip, optional=True)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    num_steps: int = 40 * 20642
    log_every: int = 50  # metrics leave the device (and go to metrics.jsonl) this often
    ckpt_every: int = 1000
    max_to_keep: int = 3
    max_seconds: float | None = None  # stop (and checkpoint) after this wall time
    # max_seconds leaves out the seconds XLA spends compiling the step's shapes (or loading them from
    # the compile cache), so a budget buys the same training on a cold cache as on a warm one
    max_seconds_excludes_compile: bool = False
    tensorboard: bool = True
    eval_every: int | None = None  # validate on data.val_split this often; keeps the best checkpoint
    eval_pairs: int = 32  # validation pairs per evaluation (drawn per scene with a fixed seed: data.subsets)
    # which validation figure picks the best checkpoint (lower is better): loss | rre_median |
    # rte_median | rr_error (1 - registration recall by RMSE, eval.rr_rmse)
    best_metric: str = "loss"
    # one device: the train step serialized per input shape to WORKDIR/compiled (jax.export), so a
    # resumed run skips tracing it (psreg_jax/exported_step.py)
    export_step: bool = True
    # a resumed run loads those programs on a background thread from its start, while it restores
    # the state and reads its first batch (exported_step.StepPrewarmer)
    prewarm_step: bool = True
    # a fresh run starts from these weights (a shipped model's name, an export file or a workdir;
    # same architecture) with a new optimizer; "" = random init. Ignored when resuming.
    init_from: str = ""
    # take only init_from's parameters whose path and shape this model shares (e.g. a GeoTransformer
    # or PEAL model from a PSReg one: all but the FFNs / MoEs and the prior embedding); the others
    # keep their fresh init, and WORKDIR/init_from.json lists both
    init_from_partial: bool = False

    def __post_init__(self):
        w = "train."
        for name in ("num_steps", "log_every", "ckpt_every", "max_to_keep", "eval_pairs"):
            checks.integer_at_least(w + name, getattr(self, name), 1)
        checks.positive(w + "max_seconds", self.max_seconds, optional=True)
        checks.integer_at_least(w + "eval_every", self.eval_every, 1, optional=True)
        checks.choice(w + "best_metric", self.best_metric, ("loss", "rre_median", "rte_median", "rr_error"))


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """How training spreads over devices: the global batch (data.batch_size pairs) is split over
    every device of every process; expert_parallel > 1 also splits each SwitchMoE's experts over
    a mesh axis of that size (devices = data x expert_parallel), tokens exchanged by all-to-all."""

    expert_parallel: int = 1

    def __post_init__(self):
        checks.integer_at_least("mesh.expert_parallel", self.expert_parallel, 1)


METHODS = ("model", "fpfh_ransac", "icp")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    max_pairs: int | None = None  # per split; None = all
    methods: tuple[str, ...] = METHODS  # model = this config's network
    ransac_samples: tuple[int, ...] = (5000, 2500, 1000, 500, 250)  # 3DMatch-like: RANSAC on the top-N matches
    ransac_distance: float = 0.05
    ransac_iterations: int = 50000  # Open3D RANSAC (the papers' "RANSAC-50k")
    ransac_confidence: float = 0.999
    fpfh_voxel: float = 0.05  # the FPFH + RANSAC baseline (and the fpfh prior); tune: psreg_jax.tune_baselines
    fpfh_normal_factor: float = 2.0  # normals within this many voxels
    fpfh_feature_factor: float = 5.0  # FPFH within this many voxels
    fpfh_orient: str = "none"  # normal signs: none (Open3D's, pose-dependent) | centroid (towards the centroid)
    icp_distance: float = 0.1  # point-to-plane ICP from identity: max correspondence distance
    # 3DMatch: folder of <split>/<scene>/gt.log + gt.info (the official benchmark files; "" = use
    # <data.root>/metadata/benchmarks when it exists); every row then gets the official recall
    # ("rr_official") by scoring the est.log files written
    benchmark_dir: str = ""
    success_rre: float = 5.0  # objects: success at RRE < 5 deg and RTE < 0.1 x object radius
    success_rte: float = 0.1
    rr_rmse: float = 0.2  # scans: registered when the RMSE under T_gt^-1 T_est is below this (m)
    inlier_radius: float = 0.1  # scans: IR counts correspondences within this under T_gt (m)
    fmr_inlier_ratio: float = 0.05  # scans: FMR counts pairs with IR above this
    # a registration whose fitness (psreg_jax.confidence) is below this is reported valid=False;
    # calibrate on a validation split: experiments/calibrate_confidence.py
    min_fitness: float = 0.0
    # ... and one whose fitness margin over a different pose (after a pose search) is below this
    min_margin: float = 0.0

    def __post_init__(self):
        w = "eval."
        checks.integer_at_least(w + "max_pairs", self.max_pairs, 1, optional=True)
        for m in self.methods:
            checks.choice(w + "methods", m, METHODS)
        for k in self.ransac_samples:
            checks.integer_at_least(w + "ransac_samples", k, 3)
        for name in ("ransac_distance", "fpfh_voxel", "fpfh_normal_factor", "fpfh_feature_factor", "icp_distance", "success_rre", "success_rte", "rr_rmse",
                     "inlier_radius"):
            checks.positive(w + name, getattr(self, name))
        checks.integer_at_least(w + "ransac_iterations", self.ransac_iterations, 1)
        checks.number(w + "ransac_confidence", self.ransac_confidence, lo=0.0, lo_open=True, hi=1.0)
        checks.fraction(w + "fmr_inlier_ratio", self.fmr_inlier_ratio)
        checks.fraction(w + "min_fitness", self.min_fitness)
        checks.fraction(w + "min_margin", self.min_margin)
        checks.choice(w + "fpfh_orient", self.fpfh_orient, ("none", "centroid"))


@dataclasses.dataclass(frozen=True)
class LossConfig:
    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    # Switch load-balancing: the paper writes L = L_c + L_f + L_g with coefficient 1; Switch's L_g
    # carries its own alpha = 0.01, which is this weight (summed over PSMoE layers)
    balance_weight: float = 0.01
    router_z_weight: float = 0.0
    # overlap-aware circle loss (spec 5.1; 3DMatch and ModelNet alike)
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1
    positive_radius: float = 0.05  # point-matching NLL: ground-truth matches within this (spec 5.2)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("log_scale", "positive_radius"):
                checks.positive(f"loss.{f.name}", v)
            else:
                checks.number(f"loss.{f.name}", v, lo=0.0)


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole experiment, typed and validated; `translate` makes one from the surface."""

    name: str = "geotransformer_3dmatch"
    seed: int = 7351
    # persistent XLA compilation cache of train / evaluate / demo: "auto" ($PSREG_COMPILE_CACHE, else
    # JAX_COMPILATION_CACHE_DIR, else <psreg cache>/xla), "off", or a folder (psreg_jax/compile_cache.py)
    compile_cache: str = "auto"
    pyramid: PyramidConfig = PyramidConfig()
    bucket: BucketRule = BucketRule(128)
    model: ModelConfig = ModelConfig()
    prior: PriorConfig = PriorConfig()
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    loss: LossConfig = LossConfig()
    mesh: MeshConfig = MeshConfig()

    def __post_init__(self):
        moe = self.model.moe
        if self.mesh.expert_parallel > 1 and (not moe.enabled or moe.num_experts % self.mesh.expert_parallel):
            checks.fail("mesh.expert_parallel", self.mesh.expert_parallel,
                        f"must divide model.num_experts = {moe.num_experts} of a MoE model" if moe.enabled
                        else "needs a MoE model (model.moe = 'vanilla' or 'prior')")
        if self.model.geometry != self.pyramid:
            raise ConfigError("model.geometry must be the config's pyramid (build configs with translate())")
        if self.model.moe.router is Router.PRIOR and self.prior.train_source == "none" \
                and self.prior.eval_source == "none":
            raise ConfigError("model.moe = 'prior' needs a prior source: set prior.train_source and/or "
                              "prior.eval_source")

    def surface(self) -> ml_collections.ConfigDict:
        return to_surface(self)


# ---- surface <-> typed: the names users type, mapped once

# model.<surface key> -> MoEConfig field
MOE_KEYS = {"moe": "router", "coding": "coding", "num_experts": "num_experts", "expert_dim": "expert_dim",
            "capacity_factor_train": "capacity_factor_train", "capacity_factor_eval": "capacity_factor_eval",
            "min_capacity": "min_capacity", "moe_layers": "layers", "moe_dispatcher": "dispatcher"}
# model.<alias> -> PyramidConfig field it must agree with
GEOMETRY_ALIASES = {"num_stages": "num_stages", "fine_stage": "fine_stage", "init_radius": "radius",
                    "num_points_in_patch": "patch_size"}
BUCKET_KEYS = {"bucket_multiple": "multiple", "bucket_growth": "growth", "bucket_shapes": "shapes"}
SECTIONS = {"prior": PriorConfig, "data": DataConfig, "optim": OptimConfig, "train": TrainConfig,
            "eval": EvalConfig, "loss": LossConfig, "mesh": MeshConfig}


def _hint(cls, name: str):
    """The declared type of a field, Optional stripped: (type, is_optional)."""
    t = typing.get_type_hints(cls)[name]
    args = typing.get_args(t)
    if isinstance(t, types.UnionType) or typing.get_origin(t) is typing.Union:
        inner = [a for a in args if a is not type(None)]
        return inner[0], True
    return t, False


def _to_surface_value(cls, name: str, value):
    base, _ = _hint(cls, name)
    if value is None:
        origin = typing.get_origin(base) or base
        return config_dict.placeholder(origin)
    if isinstance(value, enum.Enum):
        return value.value
    return tuple(value) if isinstance(value, list) else value


def _section(obj, skip=(), rename=None) -> ml_collections.ConfigDict:
    out = ml_collections.ConfigDict()
    rename = rename or {}
    for f in dataclasses.fields(obj):
        if f.name not in skip:
            out[rename.get(f.name, f.name)] = _to_surface_value(type(obj), f.name, getattr(obj, f.name))
    return out


def to_surface(cfg: Config) -> ml_collections.ConfigDict:
    """The ml-collections view of a typed config (what config files edit and exports store)."""
    c = ml_collections.ConfigDict()
    c.name, c.seed, c.compile_cache = cfg.name, cfg.seed, cfg.compile_cache
    c.pyramid = _section(cfg.pyramid)
    m = cfg.bucket.multiple
    c.pyramid.bucket_multiple = m if isinstance(m, tuple) else (m,)  # one value for all stages, or one per stage
    c.pyramid.bucket_growth = _to_surface_value(BucketRule, "growth", cfg.bucket.growth)
    c.pyramid.bucket_shapes = tuple(tuple(shape) for shape in cfg.bucket.shapes)  # () = no ladder
    c.model = _section(cfg.model, skip=("geometry", "moe"))
    inverse = {v: k for k, v in MOE_KEYS.items()}
    for key, value in _section(cfg.model.moe, skip=("router_init_std", "expert_axis"), rename=inverse).items():
        c.model[key] = value
    for alias in GEOMETRY_ALIASES:  # None = take pyramid.*
        c.model[alias] = config_dict.placeholder(float if alias == "init_radius" else int)
    for name in SECTIONS:
        c[name] = _section(getattr(cfg, name))
    return c


def base_config() -> ml_collections.ConfigDict:
    """GeoTransformer's 3DMatch setting (no MoE, no prior); experiments change it."""
    return to_surface(Config())


def _convert(cls, name: str, value, where: str):
    base, optional = _hint(cls, name)
    if value is None:
        if not optional:
            checks.fail(where, value, "a value is required")
        return None
    if isinstance(base, type) and issubclass(base, enum.Enum):
        checks.choice(where, value.value if isinstance(value, enum.Enum) else value, [e.value for e in base])
        return base(value.value if isinstance(value, enum.Enum) else value)
    origin = typing.get_origin(base) or base
    if origin is tuple:
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            value = (value,)
        return tuple(value)
    if base is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if base in (int, float, str, bool) and not isinstance(value, base):
        checks.fail(where, value, f"must be {base.__name__}")
    return value


def _unknown(section: str, keys, known) -> None:
    extra = sorted(set(keys) - set(known))
    if extra:
        close = difflib.get_close_matches(extra[0], list(known), n=1)
        hint = f" (did you mean {section}.{close[0]}?)" if close else ""
        raise ConfigError(f"unknown config key {section}.{extra[0]}{hint}")


def _build(cls, section: str, values: dict, mapping: dict | None = None):
    """cls(**values) with surface names mapped (mapping {surface: field}), converted and checked."""
    mapping = mapping or {f.name: f.name for f in dataclasses.fields(cls)}
    _unknown(section, values, mapping)
    kw = {mapping[k]: _convert(cls, mapping[k], v, f"{section}.{k}") for k, v in values.items()}
    return cls(**kw)


def _geometry(pyr_values: dict, model_values: dict) -> PyramidConfig:
    pyr = _build(PyramidConfig, "pyramid", pyr_values)
    for alias, field in GEOMETRY_ALIASES.items():
        v = model_values.get(alias)
        if v is not None and v != getattr(pyr, field):
            raise ConfigError(f"model.{alias} = {v!r} disagrees with pyramid.{field.replace('radius', 'init_radius')}"
                              f" = {getattr(pyr, field)!r}; the geometry is set once, in pyramid.*")
    return pyr


def translate(c: ml_collections.ConfigDict) -> Config:
    """The surface ConfigDict -> a frozen, validated `Config` (raises ConfigError naming the field)."""
    if isinstance(c, Config):
        return c
    d = c.to_dict() if isinstance(c, ml_collections.ConfigDict) else dict(c)
    _unknown("config", d, ("name", "seed", "compile_cache", "pyramid", "model", *SECTIONS))
    pyr_values = dict(d.get("pyramid", {}))
    bucket_values = {k: pyr_values.pop(k) for k in BUCKET_KEYS if k in pyr_values}
    model_values = dict(d.get("model", {}))
    geometry = _geometry(pyr_values, model_values)
    multiple = bucket_values.get("bucket_multiple", 128)
    multiple = tuple(multiple) if isinstance(multiple, (tuple, list)) else (multiple,)
    if len(multiple) not in (1, geometry.num_stages):
        checks.fail("pyramid.bucket_multiple", multiple, f"needs one value or one per stage ({geometry.num_stages})")
    growth = bucket_values.get("bucket_growth")
    shapes = bucket_values.get("bucket_shapes") or ()
    if not isinstance(shapes, (tuple, list)) or not all(isinstance(x, (tuple, list)) for x in shapes):
        checks.fail("pyramid.bucket_shapes", shapes, "must be a tuple of shapes, each a tuple of per-stage sizes")
    shapes = tuple(tuple(x) for x in shapes)
    if any(len(x) != geometry.num_stages for x in shapes):
        checks.fail("pyramid.bucket_shapes", shapes, f"every shape needs one size per stage ({geometry.num_stages})")
    bucket = BucketRule(multiple[0] if len(multiple) == 1 else multiple,
                        None if growth is None else float(growth), shapes)
    moe = _build(MoEConfig, "model", {k: model_values.pop(k) for k in MOE_KEYS if k in model_values}, MOE_KEYS)
    for alias in GEOMETRY_ALIASES:
        model_values.pop(alias, None)
    model_fields = {f.name: f.name for f in dataclasses.fields(ModelConfig) if f.name not in ("geometry", "moe")}
    model = _build(ModelConfig, "model", model_values, model_fields)
    model = dataclasses.replace(model, geometry=geometry, moe=moe)
    sections = {name: _build(cls, name, dict(d.get(name, {}))) for name, cls in SECTIONS.items()}
    name = _convert(Config, "name", d.get("name", Config.name), "name")
    seed = _convert(Config, "seed", d.get("seed", Config.seed), "seed")
    cache = _convert(Config, "compile_cache", d.get("compile_cache", Config.compile_cache), "compile_cache")
    return Config(name=name, seed=seed, compile_cache=cache, pyramid=geometry, bucket=bucket, model=model, **sections)


def psreg_config() -> ml_collections.ConfigDict:
    """PSReg: PEAL's prior machinery + PSMoE with ordered coding in every self block."""
    c = base_config()
    c.name = "psreg_3dmatch"
    c.model.moe = "prior"
    c.model.coding = "ordered"
    c.model.one_way_attention = True
    c.prior.train_source = "gt"
    c.prior.eval_source = "model"
    c.prior.iterations = 7
    return c


def modelnet_config() -> ml_collections.ConfigDict:
    """PSReg with GeoTransformer's ModelNet model (spec 2.5) on the RPM-Net/Predator protocol."""
    c = psreg_config()
    c.name = "psreg_modelnet"
    c.data.dataset = "modelnet"
    c.data.val_split = "val"
    c.data.eval_splits = ("test",)
    c.data.augment = False  # the protocol itself draws crops, motions and noise per sample
    c.pyramid.num_stages = 3
    c.pyramid.init_voxel_size = 0.05  # -> kernel radius 0.125, sigma 0.1 (2.5 and 2.0 voxels)
    c.pyramid.neighbor_limits = (20, 28, 39)  # calibrate_neighbor_limits on protocol samples
    c.pyramid.fine_stage = 0
    c.pyramid.patch_size = 128
    c.pyramid.bucket_multiple = (768, 256, 128)
    c.model.num_correspondences = 128
    c.optim.schedule = "warmup_cosine"
    c.optim.warmup_steps = 10000
    c.train.num_steps = 400000
    c.train.ckpt_every = 10000
    return c


# config files that became variants of another: old name -> (file, variant); `--config=configs/OLD.py`
# keeps working without the file
CONFIG_ALIASES = {
    "peal_3dmatch.py": ("3dmatch.py", "peal"),
    "psreg_vanilla_smoe.py": ("3dmatch.py", "vanilla_smoe"),
    "psreg_bc.py": ("3dmatch.py", "bc"),
    "psreg_oc.py": ("3dmatch.py", "oc"),
    "psreg_tau01.py": ("3dmatch.py", "tau01"),
    "psreg_tau03.py": ("3dmatch.py", "tau03"),
}


def load_config_file(path: str | pathlib.Path, variant: str | None = None) -> ml_collections.ConfigDict:
    """Load `get_config()` from a config file (what `--config=FILE` does); `FILE:VARIANT` (or
    `variant=`) calls `get_config(VARIANT)`. An old config name of CONFIG_ALIASES loads its variant."""
    text = str(path)
    if variant is None and ":" in pathlib.Path(text).name:
        text, _, variant = text.rpartition(":")
    path = pathlib.Path(text)
    if not path.is_file() and path.name in CONFIG_ALIASES and variant is None:
        target, variant = CONFIG_ALIASES[path.name]
        path = path.with_name(target)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"psreg_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path} defines no get_config()")
    if variant is None:
        return module.get_config()
    known = getattr(module, "VARIANTS", None)
    if known is not None and variant not in known:
        raise ConfigError(f"{path} has no variant {variant!r}; it has {', '.join(sorted(known))}")
    if not inspect.signature(module.get_config).parameters:
        raise ConfigError(f"{path} takes no variant (its get_config() has no argument), got {variant!r}")
    return module.get_config(variant)


def parse_value(text: str):
    """A command-line value: a Python literal if it parses as one, else the string."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_overrides(c: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
    """Apply "a.b=value" overrides to a surface config; unknown keys and wrong types -> ConfigError."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} is not KEY=VALUE")
        parts = key.split(".")
        node = c
        for i, p in enumerate(parts):
            known = list(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
            if p not in known:
                _unknown(".".join(parts[:i]) if i else "config", [p], known)
            if i < len(parts) - 1:
                node = node[p]
        value = parse_value(text)
        if isinstance(node[parts[-1]], tuple) and not isinstance(value, (tuple, list)):
            value = (value,)  # one value where a tuple is expected (e.g. data.eval_splits=test)
        try:
            node[parts[-1]] = tuple(value) if isinstance(value, list) else value
        except (TypeError, ValueError, KeyError, AttributeError):
            old = node[parts[-1]]
            raise ConfigError(f"{key} = {text!r}: expects {type(old).__name__} like {old!r}") from None
    return c


def config_with(*overrides: str, base: ml_collections.ConfigDict | None = None) -> Config:
    """A typed config from a surface (default: `base_config()`) and "a.b=value" overrides."""
    c = base_config() if base is None else base
    return translate(apply_overrides(c, overrides))


def config_from_json(text: str, base: ml_collections.ConfigDict | None = None) -> ml_collections.ConfigDict:
    """A surface config from its JSON (exports and workdirs store it): the base config updated."""
    c = base_config() if base is None else base
    _update(c, json.loads(text), "")
    return c


def _update(c: ml_collections.ConfigDict, d: dict, prefix: str) -> None:
    for k, v in d.items():
        if k not in c:
            raise ConfigError(f"unknown config key {prefix}{k} (written by another psreg-jax version?)")
        if isinstance(v, dict) and isinstance(c[k], ml_collections.ConfigDict):
            _update(c[k], v, f"{prefix}{k}.")
        else:
            with c.ignore_type():
                c[k] = tuple(v) if isinstance(v, list) else v


__all__ = ["Config", "ConfigError", "DataConfig", "Dispatcher", "EvalConfig", "LossConfig", "MeshConfig", "ModelConfig",
           "MoEConfig", "OptimConfig", "PriorConfig", "PyramidConfig", "Router", "TrainConfig", "apply_overrides",
           "base_config", "config_from_json", "config_with", "load_config_file", "modelnet_config", "psreg_config", "to_surface",
           "translate"]
