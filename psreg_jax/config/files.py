"""Config files and overrides: `load_config_file` (with variants and old names), `apply_overrides`
(what --config.a.b=v does), a `Config` from an export's JSON. The experiment presets the config
files build on live beside them (configs/common.py)."""

from __future__ import annotations

import ast
import hashlib
import importlib.machinery
import importlib.util
import inspect
import json
import pathlib
import sys

import ml_collections

from psreg_jax.checks import ConfigError
from psreg_jax.config.surface import RETIRED_KEYS, Config, _unknown, base_config, translate


# config files that became variants of another: old name -> (file, variant); `--config=configs/OLD.py`
# keeps working without the file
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
    spec = importlib.util.spec_from_file_location(f"{config_package(path.parent)}.{path.stem}", path)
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


def config_package(folder: pathlib.Path) -> str:
    """The name of a package whose modules are the files of a config folder, so that config files
    import their shared presets relatively (`from .common import psreg_config`)."""
    folder = folder.resolve()
    name = "psreg_configs_" + hashlib.sha1(str(folder).encode()).hexdigest()[:12]
    if name not in sys.modules:
        spec = importlib.machinery.ModuleSpec(name, None, is_package=True)
        spec.submodule_search_locations = [str(folder)]
        sys.modules[name] = importlib.util.module_from_spec(spec)
    return name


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
