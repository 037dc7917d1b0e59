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
from metatwin.control.sequences.play import correct, lag_ms, plan, play
from metatwin.control.sequences.video import SequenceVideo
from metatwin.core.backend import Backend, Frame
from metatwin.core.samples import Sample

__all__ = ["run_sequence"]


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
    own = seq.targets(sample, times)
    aimed = seq.targets(sample, times + 1.0 / cfg.fps) if cfg.compensate_lag else own
    schedule = plan(model, own, aimed, sample.length_mm, feasible, cfg.smooth_v_weight)
    log.text(f"sequence: {cfg.n_frames} frames at {cfg.fps:g} fps, {cfg.generator}; worst best-feasible "
             f"max |e| {100 * float(schedule.best_feasible_max_error.max()):.2f}% L", "sequence")
    volts = schedule.volts
    if cfg.mode == "closed":
        def plant_for(target: np.ndarray, k: int) -> MeasuredPlant:
            return MeasuredPlant(plant, measure, feasible, target, sample.length_mm, name="closed", sink=sink)

        volts = correct(plant_for, model, schedule, cfg.evaluations_per_frame)
        log.text(f"closed: {cfg.n_frames} frames corrected at rest, at most {cfg.evaluations_per_frame} "
                 "evaluations each", "sequence")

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
        records, dynamics_s = play(plant, volts, cfg.fps, measure, target_at, own, schedule.best_feasible_max_error,
                                   sample.length_mm, feasible, quantise=cfg.quantise, sink=sinks, on_time=on_time)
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
        "mode": cfg.mode, "generator": cfg.generator,
    }
    frames = [{"t_s": r.t_s, "capture_t_s": r.capture_t_s, "max_abs_error": r.max_abs_error,
               "rms_error": r.rms_error, "static_max_abs_error": r.static_max_abs_error,
               "best_feasible_max_error": r.best_feasible_max_error} for r in records]
    log.text(f"sequence: played {cfg.n_frames} frames, max |e| {100 * summary['max_abs_error']:.2f}% L "
             f"(worst frame {summary['worst_frame']}), lag {summary['lag_ms']:.0f} ms, dynamics "
             f"{summary['realtime_factor']:.1f} s a device second", "sequence")
    if clip is not None:
        summary["video"] = str(video)
    return {"sequence": summary, "frames": frames}
