"""A tracking scenario's run: open the hand, calibrate and reference its palm pair, track, summarise.

Called by :func:`metatwin.control.run.run_scenario` for a scenario with a ``[tracking]`` table,
after the coupling model is identified; writes into the run's recording, folder and summary. On
the twin and HIL the hand is the twin's (:class:`~metatwin.control.tracking.hands.TwinHand`); on
the rig it is the operator's, in front of the palm cameras named by ``tracking.cameras``
(:class:`~metatwin.control.tracking.hands.CameraHand`), calibrated by ``tracking.calibration``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from metatwin.control.coupling import LinearModel
from metatwin.control.evaluate import Sink
from metatwin.control.feasible import FeasibleSet
from metatwin.control.measurement import Measure
from metatwin.control.scenario import Scenario
from metatwin.control.tracking.hands import CameraHand, HandFrame, TwinHand
from metatwin.control.tracking.loop import FrameResult, FrameRule, StampedBackend, track
from metatwin.control.tracking.palm import PalmMapping, palm_grid, palm_measure, truth_palm_measure
from metatwin.control.tracking.record import TrackingRecord
from metatwin.core.backend import Backend
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = ["check_tracking", "hand_camera", "run_tracking", "summarise"]


def check_tracking(scn: Scenario, backend: str) -> None:
    """Refuse what a tracking run cannot do on ``backend``, before anything is opened."""
    tr = scn.tracking
    if tr is None:
        return
    cfg = tr.config
    if scn.sample_spec().n_nodes != 16:
        raise ConfigError(f"{scn.path}: key 'sample' got '{scn.sample}'; allowed: a 4 x 4 sample for [tracking] "
                          "(one node per palm marker)")
    if backend == "rig":
        if not cfg.cameras:
            raise ConfigError(f"{scn.path}: key 'tracking.cameras' is empty; allowed: the palm cameras "
                              "(LEFT,RIGHT device indices, video files or a replay folder) for --backend rig")
        if not cfg.calibration:
            raise ConfigError(f"{scn.path}: key 'tracking.calibration' is empty; allowed: the palm pair's "
                              "calibration file (metatwin calibrate --scene hand) for --backend rig")
        if cfg.source == "truth":
            raise ConfigError(f"{scn.path}: key 'tracking.source' got 'truth'; allowed: 'vision' for --backend rig")
        from metatwin.rig.cameras import check_distinct

        check_distinct(str(dict(scn.hil).get("cameras", "")), cfg.cameras, "hil.cameras", "tracking.cameras")
    elif cfg.cameras:
        raise ConfigError(f"{scn.path}: key 'tracking.cameras' is set; allowed: only with --backend rig "
                          "(on the twin and HIL the hand is the twin's)")


def hand_camera(scn: Scenario) -> Any:
    """The twin's palm pair: :func:`metatwin.twin.hand.default_hand_camera` with ``[tracking.camera]``."""
    from metatwin.core.overrides import apply_overrides
    from metatwin.twin.hand import HandSpec, default_hand_camera

    assert scn.tracking is not None
    base = default_hand_camera(HandSpec(pitch_mm=scn.tracking.config.pitch_mm))
    return apply_overrides(base, {k: str(v) for k, v in scn.tracking.camera}, source=f"{scn.path} [tracking.camera]")


def _open_hand(scn: Scenario, backend: str, progress: TextIO | None) -> tuple[Any, Any]:
    """The hand source and the palm pair's calibration (a StereoCalibration)."""
    from metatwin.control.vision.calibration import load_calibration
    from metatwin.twin.gestures import schedule

    assert scn.tracking is not None
    cfg = scn.tracking.config
    sched = schedule(cfg.gestures, cfg.rise_s, cfg.hold_s, cfg.release_s)
    cal = load_calibration(cfg.calibration) if cfg.calibration else None
    if backend == "rig":
        from metatwin.rig.cameras import parse_sources

        cam = dict(scn.tracking.camera)
        source = parse_sources(cfg.cameras, width=cam.get("width_px"), height=cam.get("height_px"))
        parts = [Path(p.strip()) for p in cfg.cameras.split(",")]
        replay = (len(parts) == 1 and parts[0].is_dir()) or all(p.is_file() for p in parts)
        return CameraHand(source, sched, prompt=progress, live=not replay), cal
    from metatwin.control.vision.twin_source import ideal_calibration
    from metatwin.twin.hand import HandSpec, HandTwin

    camera = hand_camera(scn)
    hand = HandTwin(HandSpec(pitch_mm=cfg.pitch_mm), camera, seed=scn.seed)
    return TwinHand(hand, sched), cal if cal is not None else ideal_calibration(camera)


def run_tracking(scn: Scenario, plant: Backend, measure: Measure, model: LinearModel, feasible: FeasibleSet,
                 sample: Sample, log: Any, sink: Sink, progress: TextIO | None, backend: str, folder: Path,
                 pause: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Track the scenario's hand with the sample (see the module doc); return the summary's
    ``tracking`` and ``frames`` entries (fractions of L, s, ms)."""
    from metatwin.control.vision.calibration import save_calibration

    tr = scn.tracking
    assert tr is not None
    cfg = tr.config
    t0 = time.perf_counter()
    grid = palm_grid(cfg.pitch_mm)
    hand, cal = _open_hand(scn, backend, progress)
    try:
        if cal is not None:
            save_calibration(folder / "hand_calibration.yml", cal)
        if cfg.source == "truth":
            palm = truth_palm_measure
        else:
            if pause is not None and hand.live:
                pause("hold the hand at rest (palm flat, fingers straight) over the palm cameras for its reference")
            palm = palm_measure(hand, cal, grid, dz_range_mm=cfg.dz_range_mm, track_mm=cfg.track_mm,
                                reference_frames=cfg.reference_frames)
        gain = cfg.gain_for(sample.pitch_x_mm)
        mapping = PalmMapping(gain, cfg.clip * sample.length_mm)
        log.text(f"tracking: {len(cfg.gestures)} gestures ({', '.join(cfg.gestures)}) at {cfg.fps:g} fps, "
                 f"{cfg.controller} loop, palm -> sample gain {gain:.4g}, clip +-{mapping.clip_mm:.3g} mm, "
                 f"stop at f <= {cfg.descent:g} f_start or {cfg.max_iterations} iterations", "tracking")
        record = TrackingRecord(log, grid.node_xy_mm, grid.node_names)
        plant.reset()
        stamped = StampedBackend(plant)
        rule = FrameRule(cfg.descent, cfg.tolerance, cfg.max_iterations)
        if cfg.controller == "broyden":
            first = FrameRule(scn.broyden.stop_fraction, cfg.tolerance, scn.broyden.max_evaluations - 1)
        else:
            first = FrameRule(scn.experiment.stop_fraction, cfg.tolerance, scn.experiment.max_iterations)

        def on_result(hf: HandFrame, res: FrameResult) -> None:
            record.result(hf, res)
            if progress is not None:
                lost = f", lost {', '.join(res.lost_markers)}" if res.lost_markers else ""
                print(f"[tracking] t = {res.t_s:.2f} s ({res.gesture}): {res.iterations} iterations, "
                      f"{res.evaluations} evaluations, max |e| {100 * res.max_abs_error:.2f}% L, "
                      f"{res.wall_s:.2f} s{lost}", file=progress, flush=True)

        results = track(hand.frames(cfg.fps), palm, mapping, stamped, measure, model, feasible, sample.length_mm,
                        sample.node_names, controller=cfg.controller, rule=rule, first_rule=first,
                        experiment=scn.experiment, broyden=scn.broyden,
                        response_ms=0.0 if backend == "rig" else cfg.response_ms, sink=sink,
                        on_frame=record.frame, on_result=on_result)
    finally:
        hand.close()
    summary = summarise(results, cfg, gain, mapping.clip_mm, time.perf_counter() - t0,
                        0.0 if backend == "rig" else cfg.response_ms)
    line = (f"tracking ({cfg.controller}): {summary['frames']} frames, max |e| "
            f"{100 * summary['max_abs_error']:.2f}% L, RMS {100 * summary['rms_error']:.2f}% L, at most "
            f"{summary['max_iterations']} iterations a frame after the rest pose, "
            f"{summary['mean_wall_s_per_frame']:.2f} s and lag {summary['mean_lag_ms']:.0f} ms a frame")
    log.text(line, "tracking")
    if progress is not None:
        print(f"[{line}]", file=progress, flush=True)
    return {"tracking": summary, "frames": [r.row() for r in results]}


def summarise(results: list[FrameResult], cfg: Any, gain: float, clip_mm: float, wall_s: float,
              response_ms: float) -> dict[str, Any]:
    """The summary's ``tracking`` entry: over every frame, and over the frames after the first
    (the rest pose, reached without the iteration cap) for the iterations and the wall time."""
    later = results[1:] or results
    err = np.array([r.max_abs_error for r in results], dtype=float)
    rms = np.array([r.rms_error for r in results], dtype=float)
    lag = np.array([r.lag_ms for r in later], dtype=float)
    true = [r.true_max_abs_error for r in results if r.true_max_abs_error is not None]
    out: dict[str, Any] = {
        "gestures": list(cfg.gestures), "frames": len(results), "controller": cfg.controller, "fps": cfg.fps,
        "max_iterations": int(max(r.iterations for r in later)), "iteration_cap": cfg.max_iterations,
        "first_frame_iterations": results[0].iterations, "first_frame_evaluations": results[0].evaluations,
        "max_abs_error": float(np.nanmax(err)), "rms_error": float(np.sqrt(np.nanmean(rms**2))),
        "max_abs_error_after_rest": float(np.nanmax(err[1:])) if len(results) > 1 else float(err[0]),
        "mean_wall_s_per_frame": float(np.mean([r.wall_s for r in later])),
        "mean_evaluations_per_frame": float(np.mean([r.evaluations for r in later])),
        "mean_lag_ms": float(np.nanmean(lag)), "max_lag_ms": float(np.nanmax(lag)), "response_ms": response_ms,
        "descent": cfg.descent, "tolerance": cfg.tolerance, "gain": gain, "clip_mm": clip_mm,
        "worst_best_feasible_max_error": float(np.nanmax([r.best_feasible_max_error for r in results])),
        "frames_with_lost_markers": sum(1 for r in results if r.lost_markers),
        "clipped_targets": sum(r.clipped for r in results), "palm_source": cfg.source, "wall_s": wall_s,
    }
    if true:
        out["true_max_abs_error"] = float(max(true))
    return out
