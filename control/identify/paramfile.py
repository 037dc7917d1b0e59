"""The fitted twin's parameter file (``twin_params.toml``): scenario keys, read, merged and written.

The file holds tables of scenario keys, e.g.::

    [field]
    model = "magnet"
    tesla = 0.2051
    dx_mm = 3.02
    [pi]
    young_gpa = 2.897
    [perturbation]
    stiffness = {"row1.2" = 0.603}

It describes the bench's sample as measured, so each key goes where the scenario's own key goes:
``[pi]``, ``[au]``, ``[serpentine]`` and the field's strength, direction and model to every twin
of a run (plant and reference: the sample as made, in the magnet as it is), the pose
(``field.dx_mm``, ``dy_mm``, ``dtheta_deg``) and ``[perturbation]`` to the plant only (what the
model-driven process must not know). Its values replace the scenario's own; ``--set`` replaces
both. ``metatwin settle``/``response``/``network``/``export`` have one twin, which takes them all.

Allowed tables and keys: :data:`ALLOWED`. Bad input is one line naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from metatwin.core.errors import ConfigError
from metatwin.core.samples import GoldSpec, PolyimideSpec, SerpentineSpec

__all__ = ["ALLOWED", "merge_params", "params_overrides", "params_record", "read_params", "write_params"]

ALLOWED: dict[str, tuple[str, ...]] = {
    "field": ("tesla", "angle_deg", "model", "dx_mm", "dy_mm", "dtheta_deg"),
    "pi": tuple(f.name for f in dataclasses.fields(PolyimideSpec)),
    "au": tuple(f.name for f in dataclasses.fields(GoldSpec)),
    "serpentine": tuple(f.name for f in dataclasses.fields(SerpentineSpec)),
    "perturbation": ("mass_mg", "mass_beam", "mass_at", "cut", "stiffness"),
}


def read_params(path: str | Path) -> dict[str, dict[str, Any]]:
    """The file's tables (``perturbation.stiffness`` as ``BEAM:FACTOR`` entries), checked."""
    src = Path(path)
    try:
        raw = tomllib.loads(src.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--params {src}: no such parameter file") from None
    except OSError as exc:
        raise ConfigError(f"--params {src}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML ({exc})") from None
    out: dict[str, dict[str, Any]] = {}
    for table, body in raw.items():
        if table not in ALLOWED or not isinstance(body, dict):
            raise ConfigError(f"{src}: unknown table '{table}'; allowed: {', '.join(f'[{t}]' for t in ALLOWED)}")
        for key, value in body.items():
            if key not in ALLOWED[table]:
                raise ConfigError(f"{src}: unknown key '{table}.{key}'; allowed: "
                                  + ", ".join(f"{table}.{k}" for k in ALLOWED[table]))
            if table == "perturbation" and key == "stiffness":
                value = _stiffness_entries(value, src)
            elif isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{src}: key '{table}.{key}' got {value!r}; allowed: a finite number")
            out.setdefault(table, {})[key] = value
    return out


def _stiffness_entries(value: Any, src: Path) -> list[str]:
    if isinstance(value, dict):
        entries = []
        for beam, factor in value.items():
            if isinstance(factor, bool) or not isinstance(factor, int | float) or not 0 < factor <= 100:
                raise ConfigError(f"{src}: key 'perturbation.stiffness.{beam}' got {factor!r}; allowed: a factor "
                                  "in (0, 100]")
            entries.append(f"{beam}:{float(factor)!r}")
        return entries
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return list(value)
    raise ConfigError(f"{src}: key 'perturbation.stiffness' got {value!r}; allowed: a table "
                      '{"row1.2" = 0.6} or a list ["row1.2:0.6"]')


def merge_params(raw: dict[str, Any], path: str | Path) -> None:
    """Put the file's keys into a scenario's parsed tables ``raw`` (replacing the scenario's)."""
    for table, body in read_params(path).items():
        dest = raw.setdefault(table, {})
        if not isinstance(dest, dict):
            raise ConfigError(f"{path}: table '{table}' meets a scenario value that is not a table")
        dest.update(body)


def params_overrides(path: str | Path) -> dict[str, str]:
    """The file as ``--set`` overrides (``{"field.tesla": "0.2051", ...}``) for the twin's own
    commands (:func:`metatwin.twin.config.twin_config`); a command's ``--set`` goes over them."""
    out: dict[str, str] = {}
    for table, body in read_params(path).items():
        for key, value in body.items():
            if isinstance(value, list):
                out[f"{table}.{key}"] = ",".join(str(v) for v in value)
            elif isinstance(value, bool):
                out[f"{table}.{key}"] = "true" if value else "false"
            else:
                out[f"{table}.{key}"] = repr(value) if isinstance(value, float) else str(value)
    return out


def params_record(path: str | Path) -> dict[str, Any]:
    """What a run folder records of the parameter file it used: its path, content and SHA-256."""
    src = Path(path)
    data = src.read_bytes()
    return {"file": str(src), "sha256": hashlib.sha256(data).hexdigest(), "content": read_params(src)}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(float(f"{value:.7g}"))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_toml_value(str(k))} = {_toml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, Sequence):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def write_params(path: str | Path, tables: Mapping[str, Mapping[str, Any]], header: Sequence[str] = ()) -> Path:
    """Write ``tables`` (table -> key -> value; ``perturbation.stiffness`` as a beam -> factor
    table) with ``header`` lines as comments; the file reads back with :func:`read_params`."""
    out = Path(path)
    lines = [f"# {h}" if h else "#" for h in header]
    for table, body in tables.items():
        if not body:
            continue
        lines += ["", f"[{table}]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in body.items()]
    try:
        out.write_text("\n".join(lines).lstrip("\n") + "\n")
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write ({exc.strerror})") from None
    read_params(out)
    return out
