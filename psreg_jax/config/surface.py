"""The typed `Config` of a whole experiment, and the user surface (an ml-collections ConfigDict
with the flat names users type) on either side: `to_surface` / `base_config()` generated from the
dataclass defaults, `translate` back, checked."""

from __future__ import annotations

import dataclasses
import difflib
import enum
import types
import typing

import ml_collections
from ml_collections import config_dict

from psreg_jax import checks
from psreg_jax.checks import ConfigError
from psreg_jax.config.sections import (DataConfig, EvalConfig, LossConfig, MeshConfig, OptimConfig,
                                       TrainConfig)
from psreg_jax.geometry.pyramid import BucketRule, PyramidConfig
from psreg_jax.model.config import ModelConfig, MoEConfig, Router
from psreg_jax.priors.encode import PriorConfig


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole experiment, typed and validated; `translate` makes one from the surface."""

    name: str = "geotransformer_3dmatch"
    seed: int = 7351
    # persistent XLA compilation cache of train / evaluate / demo: "auto" ($PSREG_COMPILE_CACHE, else
    # JAX_COMPILATION_CACHE_DIR, else <psreg cache>/xla), "off", or a folder (psreg_jax/runtime/compile_cache.py)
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
        p = self.prior
        if (p.search_select in ("confidence", "agreement") or p.search_below_confidence > 0) \
                and not self.eval.confidence_weights:
            raise ConfigError(f"prior.search_select = {p.search_select!r} and prior.search_below_confidence need a "
                              "calibrated confidence: set eval.confidence_weights (experiments/calibrate_confidence.py)")
        if self.model.geometry != self.pyramid:
            raise ConfigError("model.geometry must be the config's pyramid (build configs with translate())")
        if self.model.moe.router is Router.PRIOR and self.prior.train_source == "none" \
                and self.prior.eval_source == "none":
            raise ConfigError("model.moe = 'prior' needs a prior source: set prior.train_source and/or "
                              "prior.eval_source")

    def surface(self) -> ml_collections.ConfigDict:
        """This config as the user surface (`to_surface`)."""
        return to_surface(self)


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


# keys of earlier versions: a config file that sets one is refused with the reason; a config stored
# with weights (exports, workdirs) drops it on reading (config_from_json)
RETIRED_KEYS = {
    "data.crop_eval": "evaluation and validation pairs are always whole fragments: no evaluation input may "
                      "depend on the ground truth (data.crop_radius crops training pairs only)",
}


def _unknown(section: str, keys, known) -> None:
    extra = sorted(set(keys) - set(known))
    for key in extra:
        if f"{section}.{key}" in RETIRED_KEYS:
            raise ConfigError(f"{section}.{key} was removed: {RETIRED_KEYS[f'{section}.{key}']}")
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
