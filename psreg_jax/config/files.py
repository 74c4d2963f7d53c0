"""Config files and overrides: `load_config_file` (with variants and old names), `apply_overrides`
(what --config.a.b=v does), the PSReg and ModelNet presets, a `Config` from an export's JSON."""

from __future__ import annotations

import ast
import importlib.util
import inspect
import json
import pathlib

import ml_collections

from psreg_jax.checks import ConfigError
from psreg_jax.config.surface import RETIRED_KEYS, Config, _unknown, base_config, translate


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
def object_config() -> ml_collections.ConfigDict:
    """The object models' narrow architecture (3 stages, 128 wide, 4 experts per PSMoE) on the
    packaged objects, ModelNet protocol: what configs/demo.py trains, and what configs/objects.py
    and the scan configs build on. Training priors are the ground truth perturbed (up to 15 deg /
    0.1) or, 30 % of the time, a random motion; at evaluation FPFH + RANSAC, then the model's own."""
    c = modelnet_config()
    c.name = "objects_base"
    c.data.dataset = "packaged_objects"
    c.data.eval_splits = ("test", "test_cgal")
    c.data.num_targets = 64
    c.data.max_gt_correspondences = 1024
    c.pyramid.patch_size = 32  # the geometry (stages, patch size, voxel -> radius) is set in pyramid.* only
    c.pyramid.bucket_multiple = (768, 384, 160)  # two or three shapes in all: few compiles
    c.model.num_correspondences = 64
    c.model.init_dim = 32
    c.model.group_norm = 8
    c.model.backbone_output_dim = 128
    c.model.transformer_hidden_dim = 128
    c.model.transformer_output_dim = 128
    c.model.num_experts = 4
    c.model.attention_block_rows = 64
    c.prior.train_source = "noisy_gt"
    c.prior.eval_source = "fpfh"
    c.prior.iterations = 3
    c.prior.max_correspondences = 512
    # the FPFH + RANSAC baseline (and prior), tuned on the pybullet validation objects:
    # python -m psreg_jax.tune_baselines --config=configs/demo.py --max-pairs 50 --voxels 0.035,0.05,0.07
    #   --normal-factors 2,3,4 --feature-factors 5,8,12   (furniture_val chose the same for configs/objects.py)
    c.eval.fpfh_voxel = 0.035
    c.eval.fpfh_normal_factor = 4.0
    c.eval.fpfh_feature_factor = 12.0
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 200
    c.train.num_steps = 1100  # ~0.8 s per step on 2 CPU cores
    c.train.max_seconds = 15 * 60.0
    c.train.log_every = 20
    c.train.ckpt_every = 250
    return c


CONFIG_ALIASES = {
    "peal_3dmatch.py": ("3dmatch.py", "peal"),
    "psreg_vanilla_smoe.py": ("3dmatch.py", "vanilla_smoe"),
    "psreg_bc.py": ("3dmatch.py", "bc"),
    "psreg_oc.py": ("3dmatch.py", "oc"),
    "psreg_tau01.py": ("3dmatch.py", "tau01"),
    "psreg_tau03.py": ("3dmatch.py", "tau03"),
    "rooms_geotransformer.py": ("rooms.py", "first"),
    "rooms_scans.py": ("rooms.py", "mix"),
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
        if f"{prefix}{k}" in RETIRED_KEYS:  # stored by an earlier version; its reason is in RETIRED_KEYS
            continue
        if k not in c:
            raise ConfigError(f"unknown config key {prefix}{k} (written by another psreg-jax version?)")
        if isinstance(v, dict) and isinstance(c[k], ml_collections.ConfigDict):
            _update(c[k], v, f"{prefix}{k}.")
        else:
            with c.ignore_type():
                c[k] = tuple(v) if isinstance(v, list) else v
