"""A sweep's cases: the swept values of each (grid, then draws), its id and seed, and its scenario
checked by :func:`~metatwin.control.scenario.load_scenario` before anything runs.

Case ids are ``c0000, c0001, ...`` in case order; each case's scenario seed is a hash of the sweep
seed and the id (:func:`case_seed`), so it does not depend on which worker runs it or when. The
case's scenario is the base scenario with, in this order: its name (``<sweep>-<id>``), the sweep's
controllers, the seed, ``[set]``, ``--set``, the swept values and, in the nominal mode,
``model.file`` (the nominal model; relative to the case folder in the resolved JSON).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.control.scenario import Scenario, load_scenario
from metatwin.control.sweep.spec import Axis, SweepSpec
from metatwin.core.errors import ConfigError

__all__ = ["NOMINAL_FROM_CASE", "Case", "base_overrides", "build_cases", "case_ids", "case_seed", "combinations",
           "draw", "toml_literal"]

#: where a case's scenario finds the nominal model, relative to ``DIR/cases/<id>/scenario.json``
NOMINAL_FROM_CASE = "../../nominal/coupling.json"


@dataclass(frozen=True)
class Case:
    """One case: its id, swept values, seed and resolved scenario (``scenario_json``: the text the
    worker loads and the case folder keeps, its ``model.file`` relative to that folder in the
    nominal mode), and ``fingerprint`` (which changes with anything the case computes from)."""

    id: str
    index: int
    params: dict[str, Any]
    seed: int
    scenario: Scenario
    scenario_json: str
    fingerprint: str


def draw(axes: tuple[Axis, ...], n: int, sampling: str, seed: int) -> list[tuple[Any, ...]]:
    """``n`` joint draws of the drawn ``axes`` (uniform in each ``[low, high]``): a Latin
    hypercube (each axis's range cut into ``n`` equal strata, one draw in each, strata paired at
    random) or independent uniform draws; reproducible from ``seed``."""
    if not axes:
        return [()]
    rng = np.random.default_rng(seed)
    d = len(axes)
    if sampling == "lhs":
        u = np.empty((n, d))
        for j in range(d):
            u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    else:
        u = rng.random((n, d))
    out = []
    for row in u:
        vals = []
        for a, t in zip(axes, row, strict=True):
            assert a.low is not None and a.high is not None
            v = a.low + float(t) * (a.high - a.low)
            vals.append(int(np.rint(v)) if a.integer else v)
        out.append(tuple(vals))
    return out


def combinations(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every case's swept values, in case order (grid first axis slowest, then the draws)."""
    grid = spec.grid_axes
    drawn = spec.drawn_axes
    draws = draw(drawn, spec.samples, spec.sampling, spec.seed)
    out = []
    for point in itertools.product(*(a.values for a in grid)):
        for d in draws:
            params = dict(zip((a.key for a in grid), point, strict=True))
            params.update(zip((a.key for a in drawn), d, strict=True))
            out.append({a.key: params[a.key] for a in spec.axes})
    return out


def case_seed(sweep_seed: int, case_id: str) -> int:
    """The scenario seed of case ``case_id``: a hash of the sweep seed and the id (0 .. 2**32 - 1),
    never of the order in which workers take the cases."""
    digest = hashlib.sha256(f"metatwin-sweep:{sweep_seed}:{case_id}".encode()).digest()
    return int.from_bytes(digest[:4], "big")


def toml_literal(value: Any) -> str:
    """``value`` as a TOML literal (what ``--set`` reads): numbers, booleans, strings, lists, tables."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"a swept value must be finite, got {value!r}")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_literal(v)}" for k, v in value.items()) + "}"
    raise ConfigError(f"a swept value must be a number, boolean, string, list or table, got {value!r}")


def case_overrides(spec: SweepSpec, case_id: str, params: dict[str, Any], nominal_file: Path | None) -> dict[str, str]:
    """The ``--set`` strings that make case ``case_id`` out of the base scenario."""
    out = {"name": json.dumps(f"{spec.name}-{case_id}")}
    if spec.controllers is not None:
        out["controllers"] = toml_literal(list(spec.controllers))
    swept = {**spec.fixed, **params}
    if "seed" not in swept and "seed" not in spec.overrides:
        out["seed"] = str(case_seed(spec.seed, case_id))
    out.update({k: toml_literal(v) for k, v in spec.fixed.items()})
    out.update(spec.overrides)
    out.update({k: toml_literal(v) for k, v in params.items()})
    if nominal_file is not None:  # the nominal model (a model.file of the base is copied there)
        out["model.file"] = json.dumps(str(nominal_file))
    return out


def base_overrides(spec: SweepSpec) -> dict[str, str]:
    """The ``--set`` strings of the nominal scenario: the base with ``[set]`` and ``--set``, no axis."""
    out = {"name": json.dumps(f"{spec.name}-nominal")}
    if spec.controllers is not None:
        out["controllers"] = toml_literal(list(spec.controllers))
    out.update({k: toml_literal(v) for k, v in spec.fixed.items()})
    out.update(spec.overrides)
    return out


def case_ids(n: int) -> list[str]:
    width = max(4, len(str(max(n - 1, 0))))
    return [f"c{i:0{width}d}" for i in range(n)]


def _canonical(scn: Scenario, nominal_file: Path | None) -> dict[str, Any]:
    d = scn.to_dict()
    if nominal_file is not None and d["model"]["file"] == str(nominal_file):
        d["model"]["file"] = NOMINAL_FROM_CASE
    return d


#: resolved-scenario keys that change no number (text, and where the file was)
UNCOMPUTED = ("path", "name", "description")


def _computed(value: Any) -> Any:
    """``value`` without its None entries (a key a newer metatwin adds, unset, changes nothing)."""
    if isinstance(value, dict):
        return {k: _computed(v) for k, v in value.items() if v is not None}
    return value


def _fingerprint(d: dict[str, Any]) -> str:
    """A hash of what the case computes from: its resolved scenario less :data:`UNCOMPUTED`."""
    body = _computed({k: v for k, v in d.items() if k not in UNCOMPUTED})
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]


def _params_text(params: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in params.items())


def build_cases(spec: SweepSpec, out_dir: Path) -> list[Case]:
    """Every case of ``spec``, each scenario checked by ``load_scenario`` (and its resolved JSON
    loaded back, as a worker will), before anything runs. ``out_dir``: the sweep folder (the
    nominal model's place, ``out_dir/nominal/coupling.json``)."""
    combos = combinations(spec)
    ids = case_ids(len(combos))
    nominal = (Path(out_dir).resolve() / "nominal" / "coupling.json") if spec.model == "nominal" else None
    cases = []
    for i, (cid, params) in enumerate(zip(ids, combos, strict=True)):
        overrides = case_overrides(spec, cid, params, nominal)
        try:
            scn = load_scenario(spec.scenario, overrides)
        except ConfigError as exc:
            where = f"case {cid} ({_params_text(params)}): " if params else ""
            raise ConfigError(f"{spec.path}: {where}{exc}") from None
        d = _canonical(scn, nominal)
        text = json.dumps(d, indent=1)
        cases.append(Case(cid, i, params, scn.seed, scn, text, _fingerprint(d)))
    if cases:
        _check_round_trip(spec, cases[0], out_dir)
    return cases


def _check_round_trip(spec: SweepSpec, case: Case, out_dir: Path) -> None:
    """The worker loads the resolved JSON, not the TOML: the two must be the same scenario."""
    with tempfile.TemporaryDirectory(prefix="metatwin-sweep-check-") as tmp:
        where = Path(tmp) / "cases" / case.id
        where.mkdir(parents=True)
        f = where / "scenario.json"
        f.write_text(case.scenario_json)
        try:
            again = load_scenario(f)
        except ConfigError as exc:
            raise ConfigError(f"{spec.path}: case {case.id}: its resolved scenario does not load again "
                              f"({exc})") from None
    a = dataclasses.replace(again, path="", model=dataclasses.replace(again.model, file=""))
    b = dataclasses.replace(case.scenario, path="", model=dataclasses.replace(case.scenario.model, file=""))
    if a != b:
        raise ConfigError(f"{spec.path}: case {case.id}: its resolved scenario.json loads as a different scenario")
