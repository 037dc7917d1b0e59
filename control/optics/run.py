"""An optical scenario's run: set up the bench, read the spots, run the loops, the extremes, summarise.

Called by :func:`metatwin.control.run.run_scenario` for a scenario with an ``[optics]`` table,
after the coupling model C is identified (on the unperturbed reference twin); it writes into the
run's recording and returns the summary's ``optics`` and ``controllers`` entries.

1. The bench (:class:`~metatwin.core.optics.OpticalBench`) from ``[optics]``; a **model twin**
   (the scenario's twin without its perturbation, as the reference C comes from) carries it too:
   it traces the beams exactly, for the spot model G and the extremes.
2. The plant's spots. The twin and HIL: the twin behind the plant renders the screen with the
   top camera (:class:`~metatwin.twin.optics.TwinOptics`). The rig: the real top camera
   (``optics.top_camera.index``, its intrinsics from ``optics.top_camera.calibration``), the
   lasers the operator's. Either way the screen's plane comes from the checkerboard laid on the
   screen (:func:`~metatwin.control.optics.screen.screen_map_from_board`: on the rig the operator
   lays it, centred, its 7-square side along the screen's width, and takes it off again), and
   the same :class:`~metatwin.control.optics.plant.CameraSpots` reads every image.
3. G: the spot difference's tangent at mid-range on the model twin; the model-driven answer.
4. Every controller after a reset of the plant (:mod:`metatwin.control.optics.loops`); its answer
   is applied once more and checked: the spots by the top camera, u5 by the stereo pair (the
   paper's ex-situ check), and on the twin both against the truth.
5. The extremes: the highest and lowest u5 that overlap the spots, on the model twin, from the
   first overlapping answer (``hybrid`` first); both applied to the plant, reached the way the
   model twin went (slowly to the answer, then through the search's steps), and measured.
6. The centre line's profile (the model twin) of the highest, lowest and optimised answers,
   and the stereo-measured nodes of the optimised one.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from metatwin.control.coupling import LinearModel
from metatwin.control.feasible import FeasibleSet
from metatwin.control.measurement import Measure
from metatwin.control.optics.config import OpticsConfig
from metatwin.control.optics.log import OpticsLog
from metatwin.control.optics.loops import (
    OpticalResult,
    ResidualModel,
    extreme_u5,
    identify_spots,
    model_answer,
    run_broyden,
    run_slsqp,
)
from metatwin.control.optics.plant import (
    CameraSpots,
    ModelU5,
    OpticalEvaluation,
    OpticalPlant,
    TruthSpots,
    TruthU5,
    VisionU5,
)
from metatwin.control.optics.screen import Intrinsics, ScreenMap, load_intrinsics, screen_map_from_board
from metatwin.control.scenario import Scenario
from metatwin.core.backend import Backend
from metatwin.core.errors import ConfigError
from metatwin.core.optics import Laser, OpticalBench, ScreenFrame
from metatwin.core.samples import Sample

__all__ = ["make_bench", "run_optics"]

#: the loop whose answer the summary's top-level figures describe, when it ran (the paper's)
PRIMARY = "hybrid"
#: steps of the ramps that bring a twin or the plant from one answer to another
RAMP_STEPS = 10
#: frames of the still checkerboard averaged into the image its pose is solved from
BOARD_FRAMES = 16


def make_bench(cfg: OpticsConfig, sample: Sample) -> OpticalBench:
    """The :class:`~metatwin.core.optics.OpticalBench` of an ``[optics]`` table."""
    lasers = tuple(Laser(b.name, b.color, b.source_mm(sample), b.direction()) for b in cfg.lasers)
    return OpticalBench(lasers, cfg.radius_mm, cfg.screen.rect(), float(cfg.top_camera.spec().distance_mm))


def _twin_intrinsics(spec: Any) -> Intrinsics:
    from metatwin.twin.render import ideal_intrinsics

    return Intrinsics(ideal_intrinsics(spec), np.array([spec.k1, spec.k2, 0.0, 0.0, 0.0]), spec.image_size)


def _spot_reader(scn: Scenario, cfg: OpticsConfig, twin: Any | None, log: OpticsLog,
                 pause: Callable[[str], None] | None) -> tuple[Any, ScreenMap | None, Callable[[], None]]:
    """The plant's spot reader, its screen map (None for ground truth) and what closes it."""
    colors = tuple(b.color for b in cfg.lasers)
    scr = cfg.screen.rect()
    if cfg.settings.spots_source == "truth":
        if twin is None:
            raise ConfigError(f"{scn.path}: key 'optics.spots_source' got 'truth'; allowed: 'camera' on the rig")
        return TruthSpots(twin.optics), None, lambda: None
    if twin is not None:
        intr = _twin_intrinsics(cfg.top_camera.spec())
        board_image = twin.optics.capture_board()
        capture: Callable[[], ScreenFrame] = twin.capture_screen
        close: Callable[[], None] = lambda: None  # noqa: E731
    else:
        from metatwin.rig.cameras import open_mono

        top = cfg.top_camera
        if not top.index or not top.calibration:
            raise ConfigError(f"{scn.path}: keys 'optics.top_camera.index' and '.calibration' are needed on the rig; "
                              "allowed: the top camera's device and its intrinsic calibration file")
        intr = load_intrinsics(top.calibration)
        cam = open_mono(top.index, width=intr.image_size[0], height=intr.image_size[1])
        if pause is None:
            cam.close()
            raise ConfigError(f"{scn.path}: the screen's checkerboard is the operator's to lay on the rig; run it "
                              "from `metatwin run`, which asks for it")
        b = cfg.screen.board()
        pause(f"lay the checkerboard of 7 x 8 squares of {b.square_mm:g} mm flat on the screen, centred, its "
              "7-square side along the screen's width; lasers off")
        shots = [cam.capture()[0].astype(np.float64) for _ in range(BOARD_FRAMES)]  # still: averaged
        board_image = np.clip(np.rint(np.mean(shots, axis=0)), 0, 255).astype(np.uint8)
        pause("take the checkerboard off the screen and switch both lasers on")

        def capture() -> ScreenFrame:
            image, t = cam.capture()
            return ScreenFrame(image, t)

        close = cam.close
    smap = screen_map_from_board(board_image, intr, cfg.screen.board())
    log.text(f"screen: the checkerboard's pose from the top camera, {smap.rms_px:.3f} px RMS, "
             f"{float(np.linalg.norm(smap.t)):.2f} mm away")
    return CameraSpots(capture, smap, colors, smap.region(scr.half_u_mm, scr.half_v_mm)), smap, close


def _u5_reader(cfg: OpticsConfig, plant: Backend, measure: Measure | None, model: LinearModel, twin: Any | None,
               node: int) -> Any:
    src = cfg.settings.u5_source
    if src == "model":
        return ModelU5(model, node)
    if src == "truth":
        if twin is None:
            raise ConfigError("optics.u5_source = 'truth' needs a twin; allowed on the rig: 'vision' or 'model'")
        return TruthU5(twin, node)
    if measure is None:
        raise ConfigError("optics.u5_source = 'vision' needs the stereo measurement (measurement.source = 'vision')")
    return VisionU5(plant, measure, node)


def _ramp(backend: Backend, feasible: FeasibleSet, v_from: NDArray[np.float64], v_to: NDArray[np.float64],
          steps: int = RAMP_STEPS) -> None:
    """Apply ``v_from`` -> ``v_to`` (P,) in ``steps`` equal steps (each projected): the volts change
    slowly, so the sample follows the quasi-static path a loop's small steps follow (a jump may
    land it in another of its stable states, docs/physics.md "Load-path dependence")."""
    a, b = np.asarray(v_from, dtype=float), np.asarray(v_to, dtype=float)
    for w in np.linspace(0.0, 1.0, steps + 1)[1:]:
        backend.apply(feasible.project(a + w * (b - a)))


def _row(res: OpticalResult, check: OpticalEvaluation, u5_stereo: float, cfg: OpticsConfig,
         length_mm: float) -> dict[str, Any]:
    """A loop's summary row; ``max_abs_error``, ``rms_error``: the held node's error |u5 - u5*| / L
    as the stereo pair measures it at the answer (the run's table; one node, so both are it)."""
    s = cfg.settings
    e = abs(u5_stereo - s.u5_target_mm) / length_mm if np.isfinite(u5_stereo) else float("nan")
    return {
        "max_abs_error": e, "rms_error": e,
        "controller": res.controller, "iterations": res.iterations, "evaluations": res.evaluations,
        "wall_s": res.wall_s, "stop_reason": res.stop_reason, "volts": check.applied_v.tolist(),
        "loss": check.loss, "optic_term": None if check.terms is None else check.terms.optic,
        "shape_term": None if check.terms is None else check.terms.shape,
        "spot_distance_mm": check.spot_distance_mm, "spot_distance_truth_mm": check.truth_distance_mm,
        "spots_found": bool(check.found), "u5_mm": check.u5_mm, "u5_stereo_mm": u5_stereo,
        "u5_truth_mm": check.truth_u5_mm, "u5_target_mm": s.u5_target_mm,
        "overlap": bool(check.found and check.spot_distance_mm < cfg.radius_mm),
    }


def run_optics(scn: Scenario, backend: str, plant: Backend, measure: Measure | None, model: LinearModel,
               feasible: FeasibleSet, sample: Sample, log: Any, progress: TextIO | None,
               pause: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run ``scn``'s optical task on ``plant`` (see the module doc); returns ``{"optics": ...,
    "controllers": [...]}`` for the run's summary. ``measure``: the stereo measurement (None
    when the scenario measures with the twin's truth)."""
    from metatwin.control.plants import open_twin_for, twin_of

    cfg = scn.optics
    assert cfg is not None
    s = cfg.settings
    t_start = time.perf_counter()
    node = sample.node_names.index(cfg.node)
    bench = make_bench(cfg, sample)
    top_spec = cfg.top_camera.spec()
    colors = [b.color for b in cfg.lasers]
    twin = twin_of(plant)
    if twin is not None:
        twin.attach_optics(bench, top_spec, cfg.screen.board())
    sink = OpticsLog(log.rec, bench, colors, twin)
    beams = ", ".join(f"{b.name} on {b.patch} at theta_x = {b.theta_x_deg:g}, theta_z = {b.theta_z_deg:g} deg"
                      for b in cfg.lasers)
    sink.text(f"optics: lasers {beams}; beam radius {cfg.radius_mm:g} mm; u5 = {cfg.node} held at "
              f"{s.u5_target_mm:g} mm")
    reader, smap, close_reader = _spot_reader(scn, cfg, twin, sink, pause)
    stereo = VisionU5(plant, measure, node) if measure is not None else None
    u5_reader = _u5_reader(cfg, plant, measure, model, twin, node)
    mt = open_twin_for(scn, perturbed=False)
    try:
        mt.attach_optics(bench, top_spec)
        mplant = OpticalPlant(mt, feasible, TruthSpots(mt.optics), TruthU5(mt, node), cfg, twin=mt, node=node,
                              name="model twin")
        d0, g = identify_spots(mplant, feasible, s.model_step_v)
        rm = ResidualModel(feasible.centre_v, d0, g, float(model.predict_mm(feasible.centre_v)[node]),
                           np.asarray(model.c_mm_per_v[node], dtype=float))
        x_model = model_answer(rm, cfg, feasible)
        predicted = rm.predict(x_model, cfg)
        d_pred = float(np.linalg.norm(predicted[:2]) / np.sqrt(max(s.w_optic, 1e-12)))
        u5_pred = float(predicted[2] / np.sqrt(max(s.w_shape, 1e-12)) + s.u5_target_mm)
        message = f"the model-driven answer predicts d = {d_pred:.3f} mm, u5 = {u5_pred:.3f} mm"
        sink.text(f"spot model G at mid-range: D0 = ({d0[0]:.2f}, {d0[1]:.2f}) mm, largest |G| "
                  f"{float(np.abs(g).max()):.2f} mm/V; {message}")

        def progress_sink(controller: str, ev: OpticalEvaluation, frame: Any) -> None:
            sink(controller, ev, frame)
            if progress is not None and ev.kind != "probe":
                truth = ev.truth_distance_mm
                note = f" (truth {truth:.3f})" if truth is not None else ""
                print(f"[{controller}] evaluation {ev.index + 1}: d = {ev.spot_distance_mm:.3f} mm{note}, "
                      f"u5 = {ev.u5_mm:.3f} mm, L = {ev.loss:.4g} ({ev.t_s:.1f} s)", file=progress, flush=True)

        rows: list[dict[str, Any]] = []
        answers: dict[str, NDArray[np.float64]] = {}
        checks: dict[str, OpticalEvaluation] = {}
        for name in s.controllers:
            plant.reset()
            op = OpticalPlant(plant, feasible, reader, u5_reader, cfg, twin=twin, node=node, name=name,
                              sink=progress_sink)
            sink.text(f"{name}: start", name)
            if name == "model":
                t0 = time.perf_counter()
                ev = op.evaluate(x_model)
                res = OpticalResult("model", ev, 1, 1, time.perf_counter() - t0, "the model-driven answer")
            elif name == "hybrid":
                res = run_slsqp(op, x_model, cfg, rm.c5_mm_per_v, controller="hybrid")
            elif name == "experiment":
                res = run_slsqp(op, feasible.centre_v, cfg, rm.c5_mm_per_v, controller="experiment")
            else:
                res = run_broyden(op, rm, x_model, cfg)
            check = op.evaluate(res.final.applied_v, kind="check")
            u5_st = float(stereo.read(check.applied_v)[0]) if stereo is not None else float("nan")
            row = _row(res, check, u5_st, cfg, sample.length_mm)
            rows.append(row)
            answers[name], checks[name] = check.applied_v, check
            sink.text(f"{name}: {res.stop_reason}; {res.evaluations} evaluations; checked: d = "
                      f"{check.spot_distance_mm:.3f} mm, u5 = {u5_st:.3f} mm (stereo)", name)
        out: dict[str, Any] = {
            "controllers": rows,
            "target": {"node": cfg.node, "u5_target_mm": s.u5_target_mm, "beam_radius_mm": cfg.radius_mm},
            "model": {"description": model.describe(), "rank": model.rank(), "condition": model.condition(),
                      "reachable": bool(d_pred < cfg.radius_mm), "message": message},
        }
        optics: dict[str, Any] = {
            "beam_radius_mm": cfg.radius_mm, "u5_target_mm": s.u5_target_mm, "node": cfg.node,
            "lasers": {b.name: b.to_dict() for b in cfg.lasers},
            "spot_model": {"d0_mm": d0.tolist(), "g_mm_per_v": g.tolist()},
            "screen_rms_px": None if smap is None else smap.rms_px,
        }
        primary = PRIMARY if PRIMARY in answers else next(
            (r["controller"] for r in rows if r["overlap"]), rows[-1]["controller"] if rows else "")
        if primary:
            row = next(r for r in rows if r["controller"] == primary)
            optics.update({
                "primary": primary, "spot_distance_mm": row["spot_distance_mm"],
                "spot_distance_truth_mm": row["spot_distance_truth_mm"], "u5_mm": row["u5_mm"],
                "u5_stereo_mm": row["u5_stereo_mm"], "u5_truth_mm": row["u5_truth_mm"],
                "evaluations": row["evaluations"], "volts": row["volts"],
            })
        profiles: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        centre_line = f"row{sample.n_rows // 2}"
        if s.extremes and primary:
            optics.update(_extremes(cfg, mplant, rm, answers[primary], plant, reader, u5_reader, twin, node,
                                    feasible, sink, progress_sink, profiles, centre_line))
        if primary:
            from metatwin.twin.optics import line_profile_mm

            mt.reset()
            _ramp(mt, feasible, feasible.centre_v, answers[primary])
            profiles["optimised"] = line_profile_mm(mt, centre_line)
            sink.profiles(profiles)
            optics["profiles"] = {k: {"x_mm": v[0].tolist(), "dz_mm": v[1].tolist()} for k, v in profiles.items()}
            if measure is not None:
                plant.reset()
                _ramp(plant, feasible, feasible.centre_v, answers[primary])
                reading = measure(plant.capture())
                on_line = [i for i, n in enumerate(sample.node_names) if n.startswith(f"n{sample.n_rows // 2}_")]
                x = sample.node_xy_mm[on_line, 0]
                dz = np.asarray(reading.dz_mm, dtype=float)[on_line]
                sink.stereo_nodes(x, dz)
                optics["profiles"]["optimised_stereo_nodes"] = {"x_mm": x.tolist(), "dz_mm": dz.tolist()}
        optics["wall_s"] = time.perf_counter() - t_start
        out["optics"] = optics
        if progress is not None and primary:
            truth = optics["spot_distance_truth_mm"]
            by = "the stereo pair" if scn.measurement.source == "vision" else "the twin's truth"
            lo, hi = optics.get("lowest_u5_mm", float("nan")), optics.get("highest_u5_mm", float("nan"))
            print(f"optics ({primary}): d = {optics['spot_distance_mm']:.3f} mm (geometric "
                  f"{float('nan') if truth is None else truth:.3f} mm; beam radius {cfg.radius_mm:g} mm), "
                  f"u5 = {optics['u5_stereo_mm']:.3f} mm by {by} (target {s.u5_target_mm:g} mm); "
                  f"overlapping u5 from {lo:.3f} to {hi:.3f} mm", file=progress, flush=True)
        return out
    finally:
        mt.close()
        close_reader()


def _extremes(cfg: OpticsConfig, mplant: OpticalPlant, rm: ResidualModel, start: NDArray[np.float64],
              plant: Backend, reader: Any, u5_reader: Any, twin: Any | None, node: int, feasible: FeasibleSet,
              sink: OpticsLog, progress_sink: Any,
              profiles: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
              centre_line: str) -> dict[str, Any]:
    """The highest and lowest u5 that overlap the spots (model twin), each checked on the plant."""
    from metatwin.twin.optics import line_profile_mm

    s = cfg.settings
    mt = mplant.backend
    mt.reset()
    _ramp(mt, feasible, feasible.centre_v, start)
    first = mplant.evaluate(start, kind="probe")  # the plant's answer seen on the model twin
    x0 = np.asarray(start, dtype=float)
    if not (first.found and first.spot_distance_mm <= s.overlap_tol_mm):
        # the plant's answer need not overlap the spots on the model twin (a perturbed plant):
        # overlap them there first, at the same target
        tight = dataclasses.replace(cfg, settings=dataclasses.replace(s, stop_spot_mm=0.5 * s.overlap_tol_mm,
                                                                      u5_source="truth"))
        res = run_broyden(OpticalPlant(mt, feasible, mplant.spots, TruthU5(mt, node), tight, twin=mt, node=node,
                                       name="model twin"), rm, x0, tight, controller="overlap")
        x0 = res.final.applied_v
    out: dict[str, Any] = {}
    for sign, key in ((1, "highest"), (-1, "lowest")):
        mt.reset()
        _ramp(mt, feasible, feasible.centre_v, x0)
        ex = extreme_u5(mplant, x0, cfg, sign)
        mt.apply(ex.volts)
        profiles[key] = line_profile_mm(mt, centre_line)
        op = OpticalPlant(plant, feasible, reader, u5_reader, cfg, twin=twin, node=node, name=key, sink=progress_sink)
        plant.reset()  # to the extreme the model twin's way: to the loop's answer, then the search's steps
        _ramp(plant, feasible, feasible.centre_v, x0)
        for a, b in zip((x0, *ex.path), (*ex.path, ex.volts), strict=True):
            _ramp(plant, feasible, a, b, steps=RAMP_STEPS // 2)
        check = op.evaluate(ex.volts, kind="check")
        sink.text(f"{key} u5 with the spots overlapping (model twin): {ex.u5_mm:.3f} mm, d = {ex.spot_distance_mm:.3f} "
                  f"mm ({ex.message}); on the plant: d = {check.spot_distance_mm:.3f} mm, u5 = {check.u5_mm:.3f} mm")
        out[f"{key}_u5_mm"] = ex.u5_mm
        out[key] = {"u5_model_twin_mm": ex.u5_mm, "spot_distance_model_twin_mm": ex.spot_distance_mm,
                    "overlap": ex.overlap, "message": ex.message, "volts": ex.volts.tolist(),
                    "plant_spot_distance_mm": check.spot_distance_mm, "plant_u5_mm": check.u5_mm,
                    "plant_u5_truth_mm": check.truth_u5_mm,
                    "plant_spots": list(check.spots.truth_status or check.spots.reasons)}
    return out
