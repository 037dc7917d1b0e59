"""A sequence scenario's run: plan, (closed mode) correct at rest, play in time, summarise.

Called by :func:`metatwin.control.run.run_scenario` for a scenario with a ``[sequence]`` table,
after the coupling model is identified; writes into the run's recording and summary.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from metatwin.control.coupling import LinearModel
from metatwin.control.evaluate import Evaluation, MeasuredPlant, Sink
from metatwin.control.feasible import FeasibleSet
from metatwin.control.measurement import Measure
from metatwin.control.scenario import Scenario
from metatwin.control.sequences.lag import compensate_lag
from metatwin.control.sequences.play import correct, lag_ms, plan, play, static_errors
from metatwin.control.sequences.response import ModalResponse, Validation, fit_response, twin_response
from metatwin.control.sequences.video import SequenceVideo
from metatwin.core.backend import Backend, Clocked, Frame
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = ["run_sequence", "sequence_response"]


def _worst(shapes_mm: np.ndarray, targets_mm: np.ndarray, length_mm: float) -> float:
    return float(np.max(np.abs(shapes_mm - targets_mm)) / length_mm)


def sequence_response(scn: Scenario, plant: Backend, static_v: np.ndarray, model: LinearModel
                      ) -> tuple[ModalResponse, Validation]:
    """The device's time response for the lag compensation: the modes of the twin behind
    ``plant`` (the twin, or the twin behind HIL), or, on the rig, of the scenario's twin, fitted
    to that twin's own motion over the schedule's largest move between two frames, and how well
    they predict it (``static_v`` (T, P): the static plan; ``model`` predicts its shapes)."""
    from metatwin.control.plants import open_twin_for, twin_of

    twin = twin_of(plant)
    owned = None
    if twin is None:
        try:
            owned = twin = open_twin_for(scn, perturbed=True)
        except ImportError as exc:
            raise ConfigError(f"{scn.path}: sequence.compensate_lag needs the twin's time response ({exc}); "
                              "set sequence.compensate_lag = false") from None
    try:
        resp = twin_response(twin)
        shapes = static_v @ model.c_mm_per_v.T
        k = int(np.argmax(np.abs(np.diff(shapes, axis=0)).max(axis=1)))
        return fit_response(twin, resp, static_v[k], static_v[k + 1], 1e3 / scn.sequence.config.fps)
    finally:
        if owned is not None:
            owned.close()


def _pre_shape(resp: ModalResponse, check: Validation, volts: np.ndarray, model: LinearModel,
               feasible: FeasibleSet, fps: float, length_mm: float, smooth_v_weight: float,
               own: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """The schedule to play, pre-shaped where the twin's modes are trusted, and its report."""
    lag: dict[str, Any] = {"modes": resp.n_modes, "f_hz": [round(float(f), 2) for f in resp.f_hz[:4]],
                           "zeta": [round(float(z), 3) for z in resp.zeta[:4]], "validation": check.to_dict(),
                           "dynamics": check.trusted}
    if not check.trusted:
        lag["text"] = (f"the twin's modes do not predict its motion here (off by {check.model_error_mm:.3f} mm "
                       f"where the static shape is off by {check.static_error_mm:.3f} mm): each frame plays its "
                       "static volts, planned for its capture instant")
        return volts, lag
    comp = compensate_lag(volts, model, resp, fps, feasible, length_mm, smooth_v_weight)
    lag["predicted_max_abs_error"] = _worst(comp.predicted_mm, own, length_mm)
    lag["predicted_uncompensated_max_abs_error"] = _worst(comp.uncompensated_mm, own, length_mm)
    lag["text"] = (f"volts pre-shaped for {resp.n_modes} modes of the twin from {resp.f_hz[0]:.1f} Hz (zeta "
                   f"{resp.zeta[0]:.2f}): predicted max |e| at the captures "
                   f"{100 * lag['predicted_max_abs_error']:.2f}% L (played as planned: "
                   f"{100 * lag['predicted_uncompensated_max_abs_error']:.2f}%)")
    return comp.volts, lag


def run_sequence(scn: Scenario, plant: Backend, measure: Measure, model: LinearModel, feasible: FeasibleSet,
                 sample: Sample, log: Any, sink: Sink, progress: TextIO | None,
                 video: Path | None = None) -> dict[str, Any]:
    """Plan, correct (closed mode) and play ``scn``'s sequence on ``plant``; return the summary's
    ``sequence`` and ``frames`` entries (fractions of L, s, ms). ``video``: also write the
    side-by-side clip there (:class:`~metatwin.control.sequences.video.SequenceVideo`)."""
    seq = scn.sequence
    assert seq is not None
    cfg = seq.config
    t0 = time.perf_counter()
    times = seq.times_s()
    # each frame's volts are planned for the target at its capture instant (one period after its
    # switch) with the lag compensation, else for the target at its switch
    aims = times + 1.0 / cfg.fps if cfg.compensate_lag else times
    own = seq.targets(sample, aims)
    schedule = plan(model, own, own, sample.length_mm, feasible, cfg.smooth_v_weight)
    log.text(f"sequence: {cfg.n_frames} frames at {cfg.fps:g} fps, {cfg.generator}; worst best-feasible "
             f"max |e| {100 * float(schedule.best_feasible_max_error.max()):.2f}% L", "sequence")
    volts = schedule.volts
    if cfg.mode == "closed":
        def plant_for(target: np.ndarray, k: int) -> MeasuredPlant:
            return MeasuredPlant(plant, measure, feasible, target, sample.length_mm, name="closed", sink=sink)

        volts = correct(plant_for, model, schedule, cfg.evaluations_per_frame)
        log.text(f"closed: {cfg.n_frames} frames corrected at rest, at most {cfg.evaluations_per_frame} "
                 "evaluations each", "sequence")
    plant.reset()  # the device rests in the safe state while the twin's response is worked out
    t_lag = time.perf_counter()
    response = sequence_response(scn, plant, volts, model) if cfg.compensate_lag else None
    lag_s = time.perf_counter() - t_lag
    static_max = None
    if cfg.compensate_lag or not isinstance(plant, Clocked):
        static_max = static_errors(plant, volts, own, sample.length_mm, feasible, measure, quantise=cfg.quantise)
    played, lag = volts, {}
    if response is not None:
        t_lag = time.perf_counter() - lag_s
        played, lag = _pre_shape(*response, volts, model, feasible, cfg.fps, sample.length_mm, cfg.smooth_v_weight,
                                 own)
        lag["wall_s"] = time.perf_counter() - t_lag
        log.text(f"lag compensation: {lag.pop('text')}", "sequence")

    def target_at(t_s: float) -> np.ndarray:
        return np.asarray(seq.targets(sample, np.array([t_s]))[0])

    now: dict[str, Any] = {}

    def on_time(t_s: float, target: np.ndarray) -> None:
        now.update(t_s=t_s, target=target)
        log.at_time("sequence", t_s, target)
        if progress is not None:
            print(f"[sequence] t = {t_s:.3f} s", file=progress, flush=True)

    clip = SequenceVideo(video, sample, cfg.fps, float(np.abs(own).max())) if video is not None else None

    def sinks(controller: str, ev: Evaluation, frame: Frame) -> None:
        sink(controller, ev, frame)
        if clip is not None:
            clip.add(frame.left, now["target"], ev.dz_mm, ev.valid, now["t_s"], ev.max_abs_error)

    try:
        records, dynamics_s = play(plant, played, cfg.fps, measure, target_at, own,
                                   schedule.best_feasible_max_error, sample.length_mm, feasible,
                                   quantise=cfg.quantise, sink=sinks, on_time=on_time, static_max=static_max,
                                   target_times_s=aims)
    finally:
        if clip is not None:
            clip.close()
    errs = np.array([r.max_abs_error for r in records])
    rms = np.array([r.rms_error for r in records])
    device_s = cfg.n_frames / cfg.fps
    summary = {
        "frames": cfg.n_frames, "fps": cfg.fps, "device_s": device_s, "wall_s": time.perf_counter() - t0,
        "dynamics_wall_s": dynamics_s, "realtime_factor": dynamics_s / device_s,
        "max_abs_error": float(np.nanmax(errs)), "rms_error": float(np.sqrt(np.nanmean(rms**2))),
        "worst_frame": int(np.nanargmax(errs)), "lag_ms": lag_ms(records, target_at, cfg.fps),
        "mode": cfg.mode, "generator": cfg.generator, "compensate_lag": cfg.compensate_lag,
        "clock": "device" if isinstance(plant, Clocked) else "wall",
    }
    if lag:
        summary["lag_compensation"] = lag
    if not isinstance(plant, Clocked):
        for key, late in (("switch_late_ms", [r.switched_t_s - r.t_s for r in records]),
                          ("capture_late_ms", [r.capture_t_s - r.t_s - 1.0 / cfg.fps for r in records])):
            summary[key] = {"median": 1e3 * float(np.median(late)), "max": 1e3 * float(np.max(late))}
    frames = [{"t_s": r.t_s, "switched_t_s": r.switched_t_s, "capture_t_s": r.capture_t_s,
               "target_t_s": r.target_t_s, "max_abs_error": r.max_abs_error, "rms_error": r.rms_error,
               "static_max_abs_error": r.static_max_abs_error,
               "best_feasible_max_error": r.best_feasible_max_error} for r in records]
    log.text(f"sequence: played {cfg.n_frames} frames, max |e| {100 * summary['max_abs_error']:.2f}% L "
             f"(worst frame {summary['worst_frame']}), lag {summary['lag_ms']:.0f} ms, dynamics "
             f"{summary['realtime_factor']:.1f} s a device second", "sequence")
    if clip is not None:
        summary["video"] = str(video)
    return {"sequence": summary, "frames": frames}
