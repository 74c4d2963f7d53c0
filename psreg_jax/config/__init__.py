"""Configuration: ml-collections files are the user surface, translated once into a typed `Config`.

    c = load_config_file("configs/demo.py")      # ml_collections.ConfigDict (what files build)
    apply_overrides(c, ["model.num_experts=16"])  # what --config.model.num_experts=16 does
    cfg = translate(c)                            # frozen, validated psreg_jax.config.Config

Every number has one home, the typed dataclass that uses it (`PyramidConfig`, `ModelConfig`,
`MoEConfig`, `PriorConfig`, and those of `config/sections.py`); `base_config()` is generated from their
defaults, so a default is written once. The surface keeps the flat names users type
(`model.num_experts`, `model.moe`, ...); the geometry the model shares with the pyramid is set in
`pyramid.*` only, and `model.num_stages / fine_stage / init_radius / num_points_in_patch` are
aliases kept for old configs and exports (they must agree with `pyramid.*`).
A bad value, an unknown key or a missing file raises `ConfigError` naming it.
"""

from psreg_jax.checks import ConfigError
from psreg_jax.config.files import (CONFIG_ALIASES, apply_overrides, config_from_json, config_with, load_config_file,
                                    parse_value)
from psreg_jax.config.sections import (DATASETS, METHODS, OBJECT_DATASETS, SCAN_DATASETS, DataConfig,
                                       EvalConfig, LossConfig, MeshConfig, OptimConfig, TrainConfig, train_mix_shares)
from psreg_jax.config.surface import Config, base_config, to_surface, translate
from psreg_jax.geometry.pyramid import BucketRule, PyramidConfig
from psreg_jax.model.config import Dispatcher, ModelConfig, MoEConfig, Router
from psreg_jax.priors.encode import PriorConfig

__all__ = ["CONFIG_ALIASES", "DATASETS", "METHODS", "OBJECT_DATASETS", "SCAN_DATASETS", "BucketRule", "Config",
           "ConfigError", "DataConfig", "Dispatcher", "EvalConfig", "LossConfig", "MeshConfig", "ModelConfig",
           "MoEConfig", "OptimConfig", "PriorConfig", "PyramidConfig", "Router", "TrainConfig", "apply_overrides",
           "base_config", "config_from_json", "config_with", "load_config_file", "parse_value", "to_surface",
           "train_mix_shares", "translate"]
