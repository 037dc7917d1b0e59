"""The sweep file: a base scenario, fixed overrides, axes, controllers and metrics (TOML).

Layout (docs/sweeps.md has the whole story)::

    [sweep]
    name = "magnet_shift_map"            # default: the file's stem
    scenario = "../4x4_magnet_shift.toml" # the base scenario, relative to this file
    controllers = ["model", "broyden"]   # default: the base scenario's
    metrics = ["max_abs_error", "rms_error", "evaluations", "wall_s"]   # per controller (default)
    model = "case"                       # "case": each case obtains C as `metatwin run` would;
                                         # "nominal": C once, on the base scenario, for every case
    seed = 0                             # each case's scenario seed derives from it and the case id
    sampling = "lhs"                     # how axes with low/high draw: "lhs" or "random"
    samples = 16                         # how many draws
    retries = 2                          # re-runs of a case whose worker died (not of a failed case)

    [set]                                # fixed overrides of the base scenario (any scenario key)
    "measurement.source" = "truth"

    [[axis]]                             # one table per axis; values in the key's own units
    key = "field.dx_mm"
    values = [-8.0, 0.0, 8.0]            # a list (any TOML values: numbers, strings, lists)
    # start = -8.0, stop = 8.0, num = 5  # or evenly spaced, both ends included
    # low = 6.75, high = 8.25            # or drawn (uniform in [low, high]; lhs or random)
    # integer = true                     # round evenly spaced or drawn values to integers

The listed and evenly spaced axes make a grid (their Cartesian product, the first axis varying
slowest); the drawn axes add ``samples`` joint draws, the same draws for every grid point
(:mod:`metatwin.control.sweep.cases` expands and checks them). A bad file, an unknown key or an
empty axis is one :class:`ConfigError` line naming the key, before anything runs.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.control.scenario import CONTROLLERS
from metatwin.core.errors import ConfigError

__all__ = ["METRICS", "Axis", "SweepSpec", "load_sweep"]

#: numbers a controller's row of a run's summary holds, collectable per controller
METRICS = ("max_abs_error", "rms_error", "evaluations", "iterations", "wall_s", "loss",
           "true_max_abs_error", "true_rms_error")
DEFAULT_METRICS = ("max_abs_error", "rms_error", "evaluations", "wall_s")
MODEL_MODES = ("case", "nominal")
SAMPLINGS = ("lhs", "random")
SWEEP_KEYS = ("name", "description", "scenario", "controllers", "metrics", "model", "seed", "sampling",
              "samples", "retries")
AXIS_KEYS = ("key", "values", "start", "stop", "num", "low", "high", "integer", "label")


@dataclass(frozen=True)
class Axis:
    """One swept scenario key: ``values`` (listed or evenly spaced), or drawn in ``[low, high]``."""

    key: str
    values: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None
    integer: bool = False
    label: str = ""

    @property
    def drawn(self) -> bool:
        return self.low is not None


@dataclass(frozen=True)
class SweepSpec:
    """A checked sweep file (not yet expanded into cases; :func:`build_cases` does that)."""

    path: Path
    text: str
    name: str
    description: str
    scenario: Path
    controllers: tuple[str, ...] | None
    metrics: tuple[str, ...]
    model: str
    seed: int
    sampling: str
    samples: int
    retries: int
    fixed: dict[str, Any]
    axes: tuple[Axis, ...]
    overrides: dict[str, str] = field(default_factory=dict)  # --set on the command line (strings)

    @property
    def grid_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if not a.drawn)

    @property
    def drawn_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.drawn)


def _fail(path: Path, where: str, message: str) -> ConfigError:
    return ConfigError(f"{path}: {where}{message}")


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _number(path: Path, where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _fail(path, where, f"key '{key}' got {value!r}; allowed: a finite number")
    return float(value)


def _axis(path: Path, i: int, raw: Any) -> Axis:
    where = f"[[axis]] {i + 1}: "
    if not isinstance(raw, dict):
        raise _fail(path, where, f"must be a table, got {raw!r}")
    for k in raw:
        if k not in AXIS_KEYS:
            raise _fail(path, where, f"unknown key '{k}'; allowed keys are: {', '.join(AXIS_KEYS)}")
    key = raw.get("key")
    if not isinstance(key, str) or not key.strip():
        raise _fail(path, where, "key 'key' is missing; allowed: a scenario key, e.g. \"field.dx_mm\"")
    where = f"[[axis]] '{key}': "
    integer = raw.get("integer", False)
    if not isinstance(integer, bool):
        raise _fail(path, where, f"key 'integer' got {integer!r}; allowed: true or false")
    label = raw.get("label", "")
    if not isinstance(label, str):
        raise _fail(path, where, f"key 'label' got {label!r}; allowed: a string")
    kinds = [name for name, keys in (("values", ("values",)), ("start/stop/num", ("start", "stop", "num")),
                                     ("low/high", ("low", "high"))) if any(k in raw for k in keys)]
    if len(kinds) != 1:
        raise _fail(path, where, "give exactly one of: values = [...], start/stop/num, low/high"
                    + (f" (got {' and '.join(kinds)})" if kinds else ""))
    if kinds[0] == "values":
        values = raw["values"]
        if not isinstance(values, list):
            raise _fail(path, where, f"key 'values' got {values!r}; allowed: a list")
        if not values:
            raise _fail(path, where, "empty axis (values = []); allowed: at least one value")
        return Axis(key, tuple(values), integer=integer, label=label)
    if kinds[0] == "start/stop/num":
        for k in ("start", "stop", "num"):
            if k not in raw:
                raise _fail(path, where, f"key '{k}' is missing; start, stop and num go together")
        num = raw["num"]
        if isinstance(num, bool) or not isinstance(num, int):
            raise _fail(path, where, f"key 'num' got {num!r}; allowed: an integer >= 1")
        if num < 1:
            raise _fail(path, where, f"empty axis (num = {num}); allowed: an integer >= 1")
        start, stop = (_number(path, where, k, raw[k]) for k in ("start", "stop"))
        grid = np.linspace(start, stop, num) if num > 1 else np.array([start])
        vals = tuple(int(np.rint(v)) if integer else round(float(v), 12) for v in grid)
        if integer and len(set(vals)) < len(vals):
            raise _fail(path, where, f"integer = true repeats values {list(vals)}; allowed: fewer points")
        return Axis(key, vals, integer=integer, label=label)
    for k in ("low", "high"):
        if k not in raw:
            raise _fail(path, where, f"key '{k}' is missing; low and high go together")
    low, high = (_number(path, where, k, raw[k]) for k in ("low", "high"))
    if not low < high:
        raise _fail(path, where, f"key 'high' got {high!r}; allowed: above low = {low!r} (an empty range)")
    return Axis(key, (), low=low, high=high, integer=integer, label=label)


def _strings(path: Path, key: str, value: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise _fail(path, "", f"key 'sweep.{key}' got {value!r}; allowed: a non-empty list of: {', '.join(allowed)}")
    for v in value:
        if v not in allowed:
            raise _fail(path, "", f"key 'sweep.{key}' got '{v}'; allowed: {', '.join(allowed)}")
    return tuple(value)


def load_sweep(path: str | Path, overrides: dict[str, str] | None = None) -> SweepSpec:
    """Read and check the sweep file ``path`` (see the module doc); ``overrides`` are ``--set``
    strings applied to every case after the file's ``[set]``. The cases are checked by
    :func:`build_cases`."""
    src = Path(path)
    try:
        text = src.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{src}: no such sweep file") from None
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read ({exc.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML ({exc})") from None
    for key in raw:
        if key not in ("sweep", "set", "axis"):
            raise _fail(src, "", f"unknown key '{key}'; allowed keys are: sweep, set, axis")
    top = raw.get("sweep", {})
    if not isinstance(top, dict):
        raise _fail(src, "", f"'sweep' must be a table, got {top!r}")
    for key in top:
        if key not in SWEEP_KEYS:
            raise _fail(src, "", f"unknown key 'sweep.{key}'; allowed keys are: "
                        + ", ".join(f"sweep.{k}" for k in SWEEP_KEYS))
    base = top.get("scenario")
    if not isinstance(base, str) or not base:
        raise _fail(src, "", "key 'sweep.scenario' is missing; allowed: the base scenario's TOML file, "
                    "relative to this file")
    base_path = (src.parent / base).resolve() if not Path(base).is_absolute() else Path(base)
    if not base_path.is_file():
        raise _fail(src, "", f"key 'sweep.scenario' got '{base}'; no such file {base_path}")
    name = top.get("name", src.stem)
    description = top.get("description", "")
    for key, value in (("name", name), ("description", description)):
        if not isinstance(value, str):
            raise _fail(src, "", f"key 'sweep.{key}' got {value!r}; allowed: a string")
    controllers = (_strings(src, "controllers", top["controllers"], CONTROLLERS)
                   if "controllers" in top else None)
    metrics = _strings(src, "metrics", top["metrics"], METRICS) if "metrics" in top else DEFAULT_METRICS
    model = top.get("model", "case")
    if model not in MODEL_MODES:
        raise _fail(src, "", f"key 'sweep.model' got {model!r}; allowed: {', '.join(MODEL_MODES)}")
    sampling = top.get("sampling", "lhs")
    if sampling not in SAMPLINGS:
        raise _fail(src, "", f"key 'sweep.sampling' got {sampling!r}; allowed: {', '.join(SAMPLINGS)}")
    ints = {}
    for key, default, lo in (("seed", 0, 0), ("samples", 0, 0), ("retries", 2, 0)):
        value = top.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise _fail(src, "", f"key 'sweep.{key}' got {value!r}; allowed: an integer >= {lo}")
        ints[key] = value
    fixed = raw.get("set", {})
    if not isinstance(fixed, dict):
        raise _fail(src, "", f"'set' must be a table of scenario keys, got {fixed!r}")
    fixed = _flatten(fixed)
    axes_raw = raw.get("axis", [])
    if not isinstance(axes_raw, list):
        raise _fail(src, "", "'axis' must be an array of tables ([[axis]])")
    axes = tuple(_axis(src, i, a) for i, a in enumerate(axes_raw))
    seen: set[str] = set()
    for a in axes:
        if a.key in seen:
            raise _fail(src, f"[[axis]] '{a.key}': ", "the key is swept twice; allowed: one axis per key")
        if a.key in fixed or a.key in (overrides or {}):
            raise _fail(src, f"[[axis]] '{a.key}': ", "the key is swept and also fixed in [set] or by --set")
        if a.key == "model.file" and top.get("model") == "nominal":
            raise _fail(src, f"[[axis]] '{a.key}': ", "sweep.model = \"nominal\" gives every case one "
                        "model; allowed: sweep.model = \"case\" to sweep model files")
        seen.add(a.key)
    drawn = [a for a in axes if a.drawn]
    if drawn and ints["samples"] < 1:
        raise _fail(src, "", f"key 'sweep.samples' got {ints['samples']}; allowed: an integer >= 1 "
                    f"(axis '{drawn[0].key}' is drawn from low/high)")
    if not drawn and ints["samples"]:
        raise _fail(src, "", f"key 'sweep.samples' got {ints['samples']}; allowed: 0 when no axis has low/high")
    return SweepSpec(src, text, name, description, base_path, controllers, metrics, model, ints["seed"],
                     sampling, ints["samples"], ints["retries"], fixed, axes, dict(overrides or {}))
