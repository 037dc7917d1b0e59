"""``metatwin run``: one scenario, every controller in turn on the same plant, one table, one run folder.

Order of a run: open the plant and (twin, HIL) the unperturbed reference twin; obtain the model C
(loaded from ``model.file`` or identified on the reference, never on the perturbed plant); solve
the model-driven inverse once; then, each after a reset of the plant, run the controllers:

- ``model``: apply the model-driven voltages, measure once (1 evaluation);
- ``experiment``: the paper's measured SLSQP from the flat surface (every port at mid-range, so no
  current flows: the same shape as 0 V, but away from the bounds that a 0 V start sits on);
- ``hybrid``: the same loop from the model-driven voltages;
- ``broyden``: the model-seeded, Broyden-corrected loop from the model-driven voltages.

On the real rig the perturbation is the operator's to make (:func:`operator_step`): the run takes
the flat reference frame and identifies C on the intact, centred sample, sets the device to 0 V and
asks (``pause``) for the magnet shift, the mass or the cut before the controllers start. With
``perturbation.after_reference = false`` the loops' flat frame is taken after that step instead.

The run folder holds ``run.rrd`` (streamed as it goes), ``scenario.json`` (resolved),
``coupling.json``, ``calibration.yml`` (when the stereo pipeline measures) and ``summary.json``.
"""

from __future__ import annotations

import datetime as _dt
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from metatwin.control.broyden import run_broyden
from metatwin.control.coupling import LinearModel, identify, load_model, save_model
from metatwin.control.evaluate import Evaluation, MeasuredPlant
from metatwin.control.experiment import LoopResult, run_experiment
from metatwin.control.feasible import FeasibleSet
from metatwin.control.inverse import InverseResult, solve_inverse
from metatwin.control.log import RunLog
from metatwin.control.measurement import Measure
from metatwin.control.probes import probe_pool_for
from metatwin.control.report import shape_error
from metatwin.control.scenario import Scenario
from metatwin.control.targets import file_target, shape_target, target_summary
from metatwin.core.backend import Backend, Frame
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample, get_sample


@dataclass(frozen=True)
class RunOutput:
    folder: Path
    rrd: Path
    summary: dict[str, Any]


def scenario_target(scn: Scenario, sample: Sample) -> np.ndarray:
    """(K,) target node displacements (mm) of the scenario (a sequence's: its first frame's; a
    tracking run's: the hand's rest pose, the zero of every palm displacement)."""
    if scn.tracking is not None:
        return np.zeros(sample.n_nodes)
    if scn.sequence is not None:
        return np.asarray(scn.sequence.targets(sample)[0])
    if scn.target.file:
        return file_target(sample, scn.target.file)
    return shape_target(sample, scn.target.shape, scn.target.amplitude)


class Progress:
    """One line per controller-chosen evaluation on ``stream`` (stderr by default)."""

    def __init__(self, stream: TextIO | None) -> None:
        self.stream = stream

    def __call__(self, controller: str, ev: Evaluation, frame: Frame) -> None:
        if self.stream is None or ev.kind != "iterate":
            return
        note = f", {ev.n_invalid} invalid" if ev.n_invalid else ""
        print(f"[{controller}] evaluation {ev.index + 1}: f = {ev.loss:.3g}, max |e| = "
              f"{100 * ev.max_abs_error:.2f}% L, RMS {100 * ev.rms_error:.2f}%{note} ({ev.t_s:.1f} s)",
              file=self.stream, flush=True)


def get_model(scn: Scenario, reference: Backend, measure: Measure, feasible: FeasibleSet,
              sample: Sample, rng: np.random.Generator) -> LinearModel:
    """Load ``model.file`` or identify C on ``reference`` (the unperturbed plant)."""
    if scn.model.file:
        return load_model(scn.model.file, sample.name)
    reference.reset()
    ident = MeasuredPlant(reference, measure, feasible, np.zeros(sample.n_nodes), sample.length_mm,
                          name="identify")
    return identify(ident, feasible, sample.name, scn.model.method, rng=rng,
                    step_v=scn.model.step_v, n_probes=scn.model.n_probes, sweep_points=scn.model.sweep_points)


def run_controller(name: str, plant: MeasuredPlant, scn: Scenario, model: LinearModel,
                   inverse: InverseResult) -> LoopResult:
    """One controller on a freshly reset plant."""
    if name == "model":
        t0 = time.perf_counter()
        ev = plant.evaluate(inverse.volts)
        # one design applied once; the solver's own count is in the summary's "model" section
        return LoopResult("model", ev, 1, 1, inverse.wall_s + time.perf_counter() - t0, inverse.message)
    if name == "experiment":
        return run_experiment(plant, plant.feasible.centre_v, scn.experiment)
    if name == "hybrid":
        return run_experiment(plant, inverse.volts, scn.experiment, controller="hybrid")
    return run_broyden(plant, model, inverse.volts, scn.broyden)


def result_row(res: LoopResult, sample: Sample, target: np.ndarray) -> dict[str, Any]:
    """The table row and its error reports (measured, and true where the backend knows it)."""
    ev = res.final
    row: dict[str, Any] = {
        "controller": res.controller, "iterations": res.iterations, "evaluations": res.evaluations,
        "max_abs_error": ev.max_abs_error, "rms_error": ev.rms_error, "wall_s": res.wall_s,
        "loss": ev.loss, "stop_reason": res.stop_reason, "volts": ev.applied_v.tolist(),
        "invalid_nodes": [sample.node_names[i] for i in np.flatnonzero(~ev.valid)],
    }
    try:
        row["measured"] = shape_error(sample, ev.dz_mm, ev.valid, target).summary()
        if ev.truth_dz_mm is not None:
            true = shape_error(sample, ev.truth_dz_mm, np.ones(sample.n_nodes, dtype=bool), target)
            row["truth"] = true.summary()
            row["true_max_abs_error"] = true.max_abs_error
            row["true_rms_error"] = true.rms_error
    except Exception as exc:  # the report is an addition; the row stands without it
        row["report_error"] = f"{type(exc).__name__}: {exc}"
    return row


def operator_step(scn: Scenario, backend: str) -> str:
    """What the operator must do to the real device between the reference and the loops ("" when
    nothing: not the rig, or no perturbation). On the twin and HIL the plant twin carries it."""
    if backend != "rig":
        return ""
    p, f = scn.perturbation, scn.field
    steps = []
    if f.dx_mm or f.dy_mm or f.dtheta_deg:
        steps.append(f"shift the sample in the magnet by dx = {f.dx_mm:g} mm, dy = {f.dy_mm:g} mm, "
                     f"dtheta = {f.dtheta_deg:g} deg")
    if p.mass_mg > 0:
        steps.append(f"hang {p.mass_mg:g} mg on beam {p.mass_beam} at {p.mass_at:g} of its length")
    if p.cut:
        steps.append(f"cut beam{'s' if len(p.cut) > 1 else ''} {', '.join(p.cut)} open")
    return "; ".join(steps)


def run_scenario(scn: Scenario, *, backend: str = "twin", rig_address: str = "", out_dir: Path | None = None,
                 progress: TextIO | None = sys.stderr, plant: Backend | None = None,
                 reference: Backend | None = None, pause: Callable[[str], None] | None = None,
                 video: Path | None = None) -> RunOutput:
    """Run every controller of ``scn`` on ``backend``; write the run folder; return the summary.

    ``plant``/``reference`` inject ready backends (tests, notebooks) instead of opening ``backend``;
    the caller then owns them (the run closes neither). ``pause(step)`` returns once the operator
    has made the perturbation ``step`` on the rig (:func:`operator_step`); a rig scenario with a
    perturbation and no ``pause`` is refused before anything is opened. ``video``: a sequence's
    side-by-side clip (docs/sequences.md).
    """
    from metatwin.control.plants import (
        calibration_for,
        check_backend,
        make_measure,
        open_plant,
        open_twin_for,
        perturb_after_reference,
        scenario_feasible_set,
    )

    if plant is None:
        check_backend(scn, backend, rig_address)
    if video is not None and scn.sequence is None:
        raise ConfigError(f"--video: {scn.path} has no [sequence]; allowed: a sequence scenario")
    if scn.tracking is not None:
        from metatwin.control.tracking.run import check_tracking

        check_tracking(scn, backend)
    step = operator_step(scn, backend)
    if step and pause is None:
        raise ConfigError(f"{scn.path}: the perturbation is the operator's on the rig ({step}); "
                          "run it from `metatwin run`, which asks for it, or leave it out with --set")
    sample = get_sample(scn.sample)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    folder = Path(out_dir) if out_dir is not None else Path("runs") / f"{scn.name}-{stamp}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scenario.json").write_text(json.dumps(scn.to_dict(), indent=1))
    feasible = scenario_feasible_set(scn)
    target = scenario_target(scn, sample)
    rng = np.random.default_rng(scn.seed)
    shown = ["sequence"] if scn.sequence is not None else ["tracking"] if scn.tracking is not None else scn.controllers
    layout = None
    if scn.tracking is not None:
        from metatwin.control.tracking.record import tracking_blueprint

        layout = tracking_blueprint()
    if scn.optics is not None:
        from metatwin.control.optics.log import optics_blueprint

        shown = scn.optics.shown
        layout = optics_blueprint(shown)
    log = RunLog(folder / "run.rrd", sample, shown, feasible.current_matrix_ma_per_v[: len(sample.beams)],
                 recording_name=f"{scn.name} on {backend}", layout=layout)
    summary: dict[str, Any] = {"scenario": scn.name, "backend": backend, "sample": sample.name,
                               "target": target_summary(target, sample.length_mm), "controllers": []}
    if scn.params:  # the fitted twin's parameter file: its path, content and hash
        from metatwin.control.identify.paramfile import params_record

        summary["params"] = params_record(scn.params)
    pool = None
    try:
        with _Borrowed(plant) if plant is not None else open_plant(scn, backend, rig_address) as plant_backend:
            if reference is None:
                reference = open_twin_for(scn, perturbed=False) if backend in ("twin", "hil") else plant_backend
                owned = reference is not plant_backend
            else:
                owned = False
            try:
                cal = calibration_for(scn, backend, folder) if "vision" in (
                    scn.measurement.source, scn.model.source) else None
                flat_from = perturb_after_reference(scn, plant_backend, reference)
                # on the rig without after_reference the loops' flat frame waits for the operator
                late_flat = bool(step) and not scn.perturbation.after_reference
                measure = None if late_flat else make_measure(scn.measurement.source, scn, plant_backend, cal,
                                                              flat_from=flat_from)
                model_measure = (measure if measure is not None and reference is plant_backend
                                 and scn.model.source == scn.measurement.source
                                 else make_measure(scn.model.source, scn, reference, cal))
                log.text(f"scenario {scn.name} on {backend}: {scn.description}")
                model = get_model(scn, reference, model_measure, feasible, sample, rng)
            finally:
                if owned:
                    reference.close()
            if step and pause is not None:
                plant_backend.reset()  # 0 V while the operator works
                log.text(f"operator: {step} (the device is at 0 V)")
                pause(step)
                log.text("operator: done")
            if measure is None:
                measure = make_measure(scn.measurement.source, scn, plant_backend, cal)
            save_model(model, folder / "coupling.json")
            log.text(model.describe())
            inverse = solve_inverse(model, target, sample.length_mm, feasible)
            log.text(f"model-driven inverse: {inverse.message} ({1e3 * inverse.wall_s:.2f} ms)")
            summary["model"] = {"description": model.describe(), "rank": model.rank(),
                                "condition": model.condition(), "inverse_s": inverse.wall_s,
                                "inverse_slsqp_iterations": inverse.iterations,
                                "predicted_max_abs_error": inverse.max_abs_error,
                                "reachable": inverse.reachable, "message": inverse.message}
            plant_backend.reset()
            plant_backend.capture()  # warm-up (the twin builds its renderer here), so no controller pays it
            sink = _Sinks(log, Progress(progress))
            pool = probe_pool_for(scn, backend if plant is None else "", measure, cal)
            if scn.sequence is not None:
                from metatwin.control.sequences.run import run_sequence

                summary.update(run_sequence(scn, plant_backend, measure, model, feasible, sample, log, sink,
                                            progress, video))
            if scn.tracking is not None:
                from metatwin.control.tracking.run import run_tracking

                summary.update(run_tracking(scn, plant_backend, measure, model, feasible, sample, log, sink,
                                            progress, backend, folder, pause))
            if scn.optics is not None:
                from metatwin.control.optics.run import run_optics

                summary.update(run_optics(scn, backend, plant_backend, measure, model, feasible, sample, log,
                                          progress, pause))
            tasks = scn.sequence is not None or scn.tracking is not None or scn.optics is not None
            for name in () if tasks else scn.controllers:
                plant_backend.reset()
                log.target(name, target)
                log.text(f"{name}: start", name)
                mp = MeasuredPlant(plant_backend, measure, feasible, target, sample.length_mm,
                                   name=name, sink=sink, probes=pool if name in ("experiment", "hybrid") else None)
                res = run_controller(name, mp, scn, model, inverse)
                row = result_row(res, sample, target)
                summary["controllers"].append(row)
                log.text(f"{name}: {res.stop_reason}; {res.evaluations} evaluations, max |e| "
                         f"{100 * row['max_abs_error']:.2f}% L", name)
                (folder / "summary.json").write_text(json.dumps(summary, indent=1))
    finally:
        if pool is not None:
            pool.close()
        log.close()
    (folder / "summary.json").write_text(json.dumps(summary, indent=1))
    return RunOutput(folder, folder / "run.rrd", summary)


class _Sinks:
    def __init__(self, *sinks: Any) -> None:
        self.sinks = sinks

    def __call__(self, controller: str, ev: Evaluation, frame: Frame) -> None:
        for s in self.sinks:
            s(controller, ev, frame)


class _Borrowed:
    """A caller's backend used as a context manager without closing it."""

    def __init__(self, backend: Backend) -> None:
        self.backend = backend

    def __enter__(self) -> Backend:
        return self.backend

    def __exit__(self, *exc: object) -> None:
        return None
