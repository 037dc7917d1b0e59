"""Checked, typed sections: a TOML table (or ``--set`` values) into a frozen dataclass.

A section is a frozen dataclass whose fields are ``bool``, ``int``, ``float``, ``str`` or
``tuple[str, ...]``; ``field(metadata=...)`` adds ``choices`` (allowed strings), ``min``/``max``
(inclusive numeric range) and ``help``. :func:`parse_section` refuses unknown keys, wrong types and
out-of-range values with one line naming the source, the key, the bad value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from metatwin.core.errors import ConfigError

T = TypeVar("T")


def choice(default: str, choices: tuple[str, ...], help: str = "") -> Any:
    return dataclasses.field(default=default, metadata={"choices": choices, "help": help})


def number(default: float | int, lo: float | None = None, hi: float | None = None, help: str = "") -> Any:
    return dataclasses.field(default=default, metadata={"min": lo, "max": hi, "help": help})


def _allowed(kind: Any, meta: Mapping[str, Any]) -> str:
    if meta.get("choices"):
        return "one of: " + ", ".join(meta["choices"])
    lo, hi = meta.get("min"), meta.get("max")
    name = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        kind, "a list of strings")
    if lo is not None and hi is not None:
        return f"{name} in [{lo}, {hi}]"
    if lo is not None:
        return f"{name} >= {lo}"
    if hi is not None:
        return f"{name} <= {hi}"
    return name


def _coerce(value: Any, kind: Any) -> Any:
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise ValueError
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ValueError
        return value
    # tuple[str, ...]
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise ValueError
    return tuple(value)


def parse_section(cls: type[T], table: Any, source: str, prefix: str) -> T:
    """Build ``cls`` from ``table`` (a dict); ``source`` names the file, ``prefix`` the section."""
    dotted = f"{prefix}." if prefix else ""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: '{prefix}' must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in table:
        if key not in fields:
            raise ConfigError(
                f"{source}: unknown key '{dotted}{key}'; allowed keys are: "
                + ", ".join(f"{dotted}{k}" for k in fields)
            )
    values: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in table:
            continue
        kind = hints[name]
        kind = kind if kind in (bool, int, float, str) else tuple
        raw = table[name]
        meta = f.metadata
        try:
            val = _coerce(raw, kind)
        except ValueError:
            raise ConfigError(
                f"{source}: key '{dotted}{name}' got {raw!r}; allowed: {_allowed(kind, meta)}"
            ) from None
        bad = (("choices" in meta and meta["choices"] and val not in meta["choices"])
               or (meta.get("min") is not None and val < meta["min"])
               or (meta.get("max") is not None and val > meta["max"]))
        if bad:
            raise ConfigError(f"{source}: key '{dotted}{name}' got {raw!r}; allowed: {_allowed(kind, meta)}")
        values[name] = val
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def literal(text: str) -> Any:
    """A ``--set`` value as TOML would read it (``3``, ``1.5``, ``true``, ``["a"]``), else the string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def set_dotted(table: dict[str, Any], key: str, value: Any, source: str) -> None:
    """Put ``value`` at dotted ``key`` in nested dict ``table`` (creating sub-tables)."""
    parts = key.split(".")
    node = table
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{source}: key '{key}': '{part}' is a value, not a table")
        node = nxt
    node[parts[-1]] = value
