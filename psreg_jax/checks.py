"""Validation of typed config values: one line naming the field, its value and what is allowed.

Every frozen config dataclass checks itself in `__post_init__` with these helpers, so a bad value
fails where it is set (`--config.model.num_experts=-1`), not deep inside XLA.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Iterable


class ConfigError(ValueError):
    """A config value, key or file that cannot be used (the message names it)."""


def fail(where: str, value: Any, allowed: str):
    raise ConfigError(f"{where} = {value!r}: {allowed}")


def number(where: str, value, *, lo=None, hi=None, lo_open=False, integer=False, optional=False):
    """Check a scalar: finite, integer if asked, within [lo, hi] (lo exclusive with lo_open)."""
    if value is None:
        if optional:
            return
        fail(where, value, "a value is required")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        fail(where, value, "must be a number")
    if integer and not float(value).is_integer():
        fail(where, value, "must be an integer")
    if not math.isfinite(value):
        fail(where, value, "must be finite")
    if lo is not None and (value <= lo if lo_open else value < lo):
        fail(where, value, f"must be {'>' if lo_open else '>='} {lo}" + (f" and <= {hi}" if hi is not None else ""))
    if hi is not None and value > hi:
        fail(where, value, f"must be <= {hi}" + (f" and {'>' if lo_open else '>='} {lo}" if lo is not None else ""))


def positive(where: str, value, optional=False, integer=False):
    number(where, value, lo=0, lo_open=True, optional=optional, integer=integer)


def choice(where: str, value, options: Iterable):
    options = tuple(options)
    if value not in options:
        fail(where, value, f"must be one of {', '.join(repr(o) for o in options)}")


def fraction(where: str, value, optional=False):
    number(where, value, lo=0.0, hi=1.0, optional=optional)


def check_fields(obj, section: str, rules: dict[str, Any]) -> None:
    """Apply `rules` {field: callable(where, value)} to a dataclass instance."""
    for name, rule in rules.items():
        rule(f"{section}.{name}", getattr(obj, name))


def field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def integer_at_least(where: str, value, lo: int, optional=False):
    number(where, value, lo=lo, integer=True, optional=optional)
