"""Input checks shared by every layer: one clear line naming the field and its allowed range.

Layer 0: imports nothing of hjb_jax. ``ConfigError`` is what a bad setting raises,
whether it came from a Hydra config, a scene description or a Python call; each
check takes the field's full name (``"element.width"``, ``"scenario.car_gap"``)
from its caller, so the message names the field the user wrote.
"""

from __future__ import annotations

import math
from dataclasses import fields, is_dataclass

import numpy as np


class ConfigError(ValueError):
    """A configuration value is out of range; the message names the field."""


def check_finite(name: str, v) -> float:
    """``float(v)``, or ``ConfigError`` naming ``name`` when it is not a finite number."""
    try:
        fv = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number (got {v!r})") from None
    if not math.isfinite(fv):
        raise ConfigError(f"{name} must be finite (got {v})")
    return fv


def check_optional_finite(name: str, v) -> float | None:
    """``None`` or ``float(v)``; ``ConfigError`` naming ``name`` unless ``v`` is null or a finite number."""
    if v is None:
        return None
    try:
        fv = float(v)
    except (TypeError, ValueError):
        fv = math.nan
    if not math.isfinite(fv):
        raise ConfigError(f"{name} must be a finite number or null (got {v!r})")
    return fv


def check_positive(name: str, v) -> float:
    """``float(v)``; ``ConfigError`` naming ``name`` unless ``v`` is a finite number > 0."""
    fv = check_finite(name, v)
    if fv <= 0:
        raise ConfigError(f"{name} must be > 0 (got {v})")
    return fv


def check_nonneg(name: str, v) -> float:
    """``float(v)``; ``ConfigError`` naming ``name`` unless ``v`` is a finite number >= 0."""
    fv = check_finite(name, v)
    if fv < 0:
        raise ConfigError(f"{name} must be >= 0 (got {v})")
    return fv


def check_int_at_least(name: str, v, lo: int) -> int:
    """``int(v)``; ``ConfigError`` naming ``name`` unless ``v`` is an integer (not a bool) >= ``lo``."""
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
        raise ConfigError(f"{name} must be an integer >= {lo} (got {v!r})")
    return int(v)


def check_pair(name: str, v) -> list[float]:
    """``[x, y]`` as floats; ``ConfigError`` naming ``name`` unless ``v`` is a finite pair."""
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a pair of numbers (got {v!r})") from None
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{name} must be a finite pair [x, y] (got {v!r})")
    return a.tolist()


def check_all_finite(cfg, prefix: str = "") -> None:
    """NaN or inf anywhere in a dataclass config is an error, even in a field the chosen kind
    does not read (e.g. ``element.width`` of a circle): it is almost surely a typo or a broken
    sweep. Walks nested dataclasses and lists of numbers."""
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if is_dataclass(v):
            check_all_finite(v, f"{name}.")
            continue
        if v is None or isinstance(v, str):
            continue
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            continue  # strings, ragged lists: the field's own check reports them
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{name} must be finite (got {v})")
