"""``metatwin identify`` as a function: the measurements (a fresh probe set on a backend, or a run
folder), the fit, and the parameter file of the fitted twin.

The twin the fit starts from is the scenario's plant twin (:func:`metatwin.control.plants.twin_parts`:
its sample and materials, field and pose, perturbation; with ``--params``, an earlier fit). On
the twin and HIL backends the plant may be another twin (``truth``: the scenario with
``--truth-set`` keys the fit does not see), a rehearsal against a hidden truth.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from metatwin.control.identify.acquire import averaged, measure_drives, probe_volts, run_folder_drives
from metatwin.control.identify.data import Drives
from metatwin.control.identify.fanout import get_mapper
from metatwin.control.identify.fit import FitResult, fit_twin
from metatwin.control.identify.keys import STIFFNESS_PREFIX, FitKey, TwinSetup, parse_fit
from metatwin.control.identify.paramfile import write_params
from metatwin.control.scenario import Scenario
from metatwin.core.errors import ConfigError

__all__ = ["IdentifyOptions", "acquire", "header_lines", "identify", "params_tables", "start_setup", "write_result"]


@dataclass(frozen=True)
class IdentifyOptions:
    """What to fit and how (the ``metatwin identify`` options; see docs/identify.md)."""

    fit: str
    backend: str = "twin"
    rig_address: str = ""
    from_folder: str = ""
    probe_set: str = "lsq"
    probes: int = 12
    heldout: int = 4
    walk_step_v: float = 0.2
    amplitude: float = 1.0
    noise_mm: float = 0.01
    max_evaluations: int = 30
    resolution: dict[str, float] = field(default_factory=dict)
    fanout: str = "serial"
    workers: int = 0
    max_drives: int = 40
    f1_hz: float | None = None
    f1_sigma_hz: float = 0.1
    measure_f1: bool = False
    frames: int = 1
    screen: bool = True


def start_setup(scn: Scenario) -> TwinSetup:
    """The twin the fit starts from: the scenario's plant twin."""
    from metatwin.control.plants import twin_parts

    return TwinSetup(*twin_parts(scn, perturbed=True))


def acquire(scn: Scenario, opts: IdentifyOptions, truth: Scenario | None = None,
            progress: TextIO | None = sys.stderr) -> tuple[Drives, tuple[TwinSetup, Any] | None]:
    """The measured drives: from ``opts.from_folder``, or a fresh probe set on ``opts.backend``
    (its plant ``truth``, default ``scn``); and, where the plant is a twin, its setup and model
    (a donor the fit's twin can start from without a build of its own)."""
    if opts.from_folder:
        if truth is not None:
            raise ConfigError("--truth-set: a run folder's measurements are what they are; use it with a fresh probe "
                              "set (no --from)")
        return run_folder_drives(opts.from_folder, scn, opts.max_drives, opts.heldout), None
    from metatwin.control.evaluate import MeasuredPlant
    from metatwin.control.plants import (
        TruthOnly,
        calibration_for,
        check_backend,
        make_measure,
        open_plant,
        scenario_feasible_set,
        twin_of,
    )

    plant_scn = truth or scn
    if truth is not None and opts.backend not in ("twin", "hil"):
        raise ConfigError("--truth-set: only --backend twin or hil has a twin to hide a truth in")
    check_backend(plant_scn, opts.backend, opts.rig_address)
    feasible = scenario_feasible_set(plant_scn)
    rng = np.random.default_rng(scn.seed)
    fit_v, held_v = probe_volts(feasible, opts.probe_set, opts.probes, opts.heldout, rng, opts.walk_step_v,
                                scn.model.sweep_points, opts.amplitude)
    sample = plant_scn.sample_spec()
    with tempfile.TemporaryDirectory() as tmp, open_plant(plant_scn, opts.backend, opts.rig_address) as opened:
        # the twin's truth needs no pictures: its frames skip the render
        plant = TruthOnly(opened) if opts.backend == "twin" and scn.measurement.source == "truth" else opened
        cal = calibration_for(plant_scn, opts.backend, Path(tmp)) if scn.measurement.source == "vision" else None
        measure = averaged(make_measure(scn.measurement.source, plant_scn, plant, cal), plant, opts.frames)
        mp = MeasuredPlant(plant, measure, feasible, np.zeros(sample.n_nodes), sample.length_mm, name="identify",
                           sink=_ProbeProgress(progress))
        drives = measure_drives(mp, fit_v, held_v,
                                f"{len(fit_v)} + {len(held_v)} {opts.probe_set} probes on {opts.backend} "
                                f"({scn.measurement.source} measurement, {opts.frames} frame"
                                f"{'s' if opts.frames > 1 else ''} a probe)")
        twin = twin_of(opened)
        donor = None if twin is None else (
            TwinSetup(twin.sample, twin.field_spec, twin.perturbation, twin.sim), twin.reduced)
        if opts.measure_f1:
            drives = dataclasses.replace(drives, first_mode_hz=_plant_first_mode(twin, opts),
                                         first_mode_sigma_hz=opts.f1_sigma_hz)
        return drives, donor


def _plant_first_mode(twin: Any, opts: IdentifyOptions) -> float:
    """The plant twin's first mode (Hz) at its 0 V state: what a ring-down of the bench gives."""
    if twin is None:
        raise ConfigError("--measure-f1: only a twin plant (--backend twin or hil) has a first mode to compute; "
                          "give the bench's with --f1-hz")
    if twin.sim.model != "corot":
        raise ConfigError("--measure-f1: the first mode is computed on the corotational model (sim.model = corot)")
    from metatwin.twin.sensitivity import first_mode_hz

    twin.reset()
    return first_mode_hz(twin.reduced, twin.snapshot().q)


class _ProbeProgress:
    def __init__(self, stream: TextIO | None) -> None:
        self.stream = stream

    def __call__(self, controller: str, ev: Any, frame: Any) -> None:
        if self.stream is not None:
            note = f", {ev.n_invalid} invalid" if ev.n_invalid else ""
            print(f"[identify] probe {ev.index + 1}: max |dz| {np.nanmax(np.abs(ev.dz_mm)):.3f} mm{note} "
                  f"({ev.t_s:.1f} s)", file=self.stream, flush=True)


def identify(scn: Scenario, opts: IdentifyOptions, *, truth: Scenario | None = None,
             truth_values: dict[str, Any] | None = None, progress: TextIO | None = sys.stderr) -> FitResult:
    """Measure (or read) the drives and fit ``opts.fit`` of the scenario's twin to them."""
    start = start_setup(scn)
    keys = parse_fit(opts.fit, start.sample, start.perturbation.cut, opts.resolution)
    drives, donor = acquire(scn, opts, truth, progress)
    if opts.f1_hz is not None:
        drives = dataclasses.replace(drives, first_mode_hz=opts.f1_hz, first_mode_sigma_hz=opts.f1_sigma_hz)
    with get_mapper(opts.fanout, opts.workers) as mapper:
        result = fit_twin(start, keys, drives, noise_mm=opts.noise_mm, max_evaluations=opts.max_evaluations,
                          mapper=mapper, progress=progress, truth=truth_values, donor=donor)
        intact = _intact_beams(result, keys) if opts.screen else []
        if intact:  # the damaged beams found, the fit again with the intact ones fixed at 1
            result = _second_stage(result, start, keys, intact, drives, opts, mapper, progress, truth_values)
    result.report["scenario"] = scn.name
    result.report["backend"] = "run folder" if opts.from_folder else opts.backend
    if scn.params:
        result.report["start_params"] = scn.params
    return result


#: beam factors fitted at least this many at once are screened (``IdentifyOptions.screen``)
SCREEN_MIN_BEAMS = 4


def _intact_beams(result: FitResult, keys: list[FitKey]) -> list[str]:
    """The fitted beams whose factor is 1 within its own 95% interval (|ln s| <= its half-width),
    where at least SCREEN_MIN_BEAMS beams were fitted and some are not (else none)."""
    beams = [k for k in keys if k.kind == "stiffness"]
    if len(beams) < SCREEN_MIN_BEAMS:
        return []
    rep = result.report
    intact = []
    for k in beams:
        entry = rep["params"].get(k.key) or rep["unidentified"].get(k.key)
        s = result.values[k.key]
        ci_u = math.inf if entry is None or entry["ci95"] is None else entry["ci95"] / s
        if rep["gauge"].get("reference") == k.key or abs(math.log(s)) <= ci_u:
            intact.append(k.beam)
    return intact if len(intact) < len(beams) else []


def _second_stage(first: FitResult, start: TwinSetup, keys: list[FitKey], intact: list[str], drives: Drives,
                  opts: IdentifyOptions, mapper: Any, progress: TextIO | None,
                  truth_values: dict[str, Any] | None) -> FitResult:
    """The fit again, from the first one's point, with the intact beams fixed at 1: the pose and
    the field are no longer shared with some forty factors that the data tell apart only
    loosely. Its intervals hold given those beams intact."""
    from metatwin.control.identify.keys import with_values

    kept = [k for k in keys if not (k.kind == "stiffness" and k.beam in intact)]
    second_start = with_values(start, {**{k.key: first.values[k.key] for k in kept},
                                       **{f"{STIFFNESS_PREFIX}{b}": 1.0 for b in intact}})
    if progress is not None:
        print(f"[identify] screen: {len(intact)} beams read as intact and are fixed at 1; fitting "
              f"{', '.join(k.key for k in kept)} again", file=progress, flush=True)
    result = fit_twin(second_start, kept, drives, noise_mm=opts.noise_mm, max_evaluations=opts.max_evaluations,
                      mapper=mapper, progress=progress, truth=truth_values, donor=first.donor)
    rep, one = result.report, first.report
    for key, p in rep["params"].items():
        p["start"] = one["params"].get(key, one["unidentified"].get(key, {})).get("start", p["start"])
    rep["nominal_heldout_max_abs_error"] = one["nominal_heldout_max_abs_error"]
    rep["nominal_heldout_rms_error"] = one["nominal_heldout_rms_error"]
    rep["nominal_fit_max_abs_error"] = one["nominal_fit_max_abs_error"]
    rep["fit"] = one["fit"]
    rep["screen"] = {
        "intact": intact, "rule": "a beam whose factor is 1 within its 95% interval is fixed at 1 and the rest "
                                  "fitted again",
        "first_stage": {k: one["fitted"][k] for k in one["fitted"]},
        "first_stage_residual_rms_mm": one["residual_rms_mm"]}
    rep["evaluations"] += one["evaluations"]
    rep["wall_s"] += one["wall_s"]
    values = {**result.values, **{f"{STIFFNESS_PREFIX}{b}": 1.0 for b in intact}}
    rep["fitted"] = {k: values[k] for k in one["fitted"]}
    return dataclasses.replace(result, values=values)


def params_tables(result: FitResult, keys: list[FitKey] | None = None) -> dict[str, dict[str, Any]]:
    """The fitted twin as parameter-file tables: every fitted key the data say anything about
    (identified; in a fixed combination, at its value on it; or only loosely, at the fit's best
    value), ``field.model`` where the pose was fitted; not a key the data do not touch at all
    (an infinite interval and in no combination: it stays the nominal), nor the stereo scale (a
    property of the cameras, not of the twin)."""
    rep = result.report
    free = {k for k in rep["free"] if not math.isfinite(rep["unidentified"].get(k, {}).get("ci95", math.inf))}
    tables: dict[str, dict[str, Any]] = {}
    stiffness: dict[str, float] = {}
    for key, value in result.values.items():
        if key in free or key == "measurement.scale":
            continue
        if key.startswith(STIFFNESS_PREFIX):
            if value != 1.0:  # (an intact beam is the default)
                stiffness[key.removeprefix(STIFFNESS_PREFIX)] = value
            continue
        table, _, leaf = key.partition(".")
        tables.setdefault(table, {})[leaf] = value
    if any(k in result.values for k in ("field.dx_mm", "field.dy_mm", "field.dtheta_deg")):
        tables.setdefault("field", {})["model"] = result.setup.field.model
        tables["field"] = {"model": tables["field"].pop("model"), **tables["field"]}
    if stiffness:
        tables.setdefault("perturbation", {})["stiffness"] = stiffness
    if "perturbation.mass_mg" in result.values and "perturbation.mass_mg" not in free:
        p = result.setup.perturbation
        tables["perturbation"].update({"mass_beam": p.mass_beam, "mass_at": p.mass_at})
    return tables


def header_lines(result: FitResult) -> list[str]:
    """The parameter file's comment lines: where the fit came from, what it fixed."""
    rep = result.report
    stamp = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    lines = [f"metatwin identify, {stamp}: sample {rep['sample']} ({rep['model']} model), {rep['source']}",
             f"fitted: {', '.join(rep['fit'])}",
             f"residual RMS {1e3 * rep['residual_rms_mm']:.2f} um; held-out max |e| "
             f"{100 * rep['heldout_max_abs_error']:.3f}% L "
             f"(the start twin {100 * rep['nominal_heldout_max_abs_error']:.3f}% L)"]
    if rep["params"]:
        lines.append("identified (value +- 95% half-width):")
        lines += [f"  {k} = {p['value']:.6g} +- {p['ci95']:.3g} {p['unit']}" for k, p in rep["params"].items()]
    if rep["combinations"]:
        lines.append("not fixed on their own; the data fix these combinations (the values below meet them):")
        lines += [f"  {expr} = {c['value']:.6g} +- {100 * c['ci95']:.3g}%" if c["ci95_is"] == "relative" else
                  f"  {expr} = {c['value']:.6g} +- {c['ci95']:.3g}" for expr, c in rep["combinations"].items()]
    more = rep["more_combinations"]
    if more["count"]:
        lines.append(f"  and {more['count']} fixed combinations of more than 4 of: {', '.join(more['keys'])}")
    loose = {k: u for k, u in rep["unidentified"].items() if k in rep["free"]}
    if loose:
        lines.append("fixed neither alone nor in a combination (their own 95% half-widths; infinite ones left out):")
        lines += [f"  {k} = {u['value']:.6g} +- {u['ci95']:.3g} {u['unit']}" for k, u in loose.items()]
    if rep["gauge"]:
        lines.append(f"gauge: {rep['gauge']['reference']} = 1 ({rep['gauge']['why']})")
    if "screen" in rep:
        lines.append(f"screen: beams read as intact and fixed at 1: {', '.join(rep['screen']['intact'])}")
    lines += [f"note: {n}" for n in rep["notes"]]
    return lines


def write_result(result: FitResult, out: str | Path) -> Path:
    """Write the fitted twin's parameter file ``out``."""
    return write_params(out, params_tables(result), header_lines(result))
