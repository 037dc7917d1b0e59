"""Dotted-key overrides (``--set pi.young_gpa=3.1``) of frozen dataclass trees.

One place parses ``key=value`` strings and applies them to nested frozen dataclasses, with
errors that name the key and list the valid choices.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

from metatwin.core.errors import ConfigError

T = TypeVar("T")


def parse_assignments(items: Iterable[str], source: str = "--set") -> dict[str, str]:
    """Split ``key=value`` strings into a dict; raise :class:`ConfigError` on a malformed item."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{source}: '{item}' is not of the form key=value")
        out[key.strip()] = value.strip()
    return out


def leaf_keys(obj: Any, prefix: str = "") -> list[str]:
    """All dotted leaf keys of a dataclass tree, e.g. ``['pi.young_gpa', ...]``."""
    keys: list[str] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            keys.extend(leaf_keys(value, name + "."))
        else:
            keys.append(name)
    return keys


def coerce(value: str | Any, like: Any, key: str, source: str, names: bool = False) -> Any:
    """Convert ``value`` to the type of ``like`` (bool, int, float, str, tuple of floats; with
    ``names``, a tuple of strings: comma-separated names, e.g. ``perturbation.cut=row1.2,col0.1``)."""
    raw: Any = value
    if names:
        parts = raw if isinstance(raw, list | tuple) else str(raw).split(",")
        out_n = tuple(str(p).strip() for p in parts if str(p).strip())
        if all(isinstance(p, str) for p in parts):
            return out_n
        raise ConfigError(f"{source}: key '{key}' got {value!r}, expected comma-separated names")
    try:
        if isinstance(like, bool):
            if isinstance(raw, bool):
                return raw
            text = str(raw).lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(like, int) and not isinstance(like, bool):
            out_i = int(raw)
            if isinstance(raw, float) and raw != out_i:
                raise ValueError
            return out_i
        if isinstance(like, float):
            out_f = float(raw)
            if not math.isfinite(out_f):
                raise ValueError
            return out_f
        if isinstance(like, tuple):
            parts = raw if isinstance(raw, list | tuple) else str(raw).split(",")
            vals = tuple(float(p) for p in parts)
            if not all(math.isfinite(v) for v in vals):
                raise ValueError
            return vals
        if isinstance(like, str) or like is None:
            return str(raw)
    except (TypeError, ValueError):
        pass
    kind = type(like).__name__ if like is not None else "str"
    raise ConfigError(f"{source}: key '{key}' got {value!r}, expected a finite {kind}")


def apply_overrides(obj: T, overrides: Mapping[str, Any], source: str = "--set") -> T:
    """Return a copy of dataclass tree ``obj`` with dotted keys replaced (values coerced).

    Unknown keys raise :class:`ConfigError` listing the valid keys.
    """
    valid = leaf_keys(obj)
    for key in overrides:
        if key not in valid:
            raise ConfigError(
                f"{source}: unknown key '{key}'; valid keys are: {', '.join(sorted(valid))}"
            )
    return _apply(obj, dict(overrides), "", source)


def _apply(obj: Any, overrides: dict[str, Any], prefix: str, source: str) -> Any:
    changes: dict[str, Any] = {}
    try:
        hints = typing.get_type_hints(type(obj))
    except (NameError, TypeError):  # an annotation only a type checker can resolve
        hints = {}
    for f in dataclasses.fields(obj):
        name = f"{prefix}{f.name}"
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            sub = {k: v for k, v in overrides.items() if k.startswith(name + ".")}
            if sub:
                changes[f.name] = _apply(value, sub, name + ".", source)
        elif name in overrides:
            changes[f.name] = coerce(overrides[name], value, name, source, names=hints.get(f.name) == tuple[str, ...])
    if not changes:
        return obj
    try:
        return dataclasses.replace(obj, **changes)
    except (ValueError, ConfigError) as exc:
        raise ConfigError(f"{source}: {exc}") from None
