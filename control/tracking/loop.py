"""The tracking loop: one target per captured hand frame, each reached from the last one.

Per frame (:func:`track`): the palm is measured, its displacements become the sample's target
(:class:`~metatwin.control.tracking.palm.PalmMapping`), and the frame's loop starts from where the
last one ended, the paper's "differential method":

- ``broyden`` (:func:`broyden_frame`): the Jacobian-update loop, warm from the last frame's
  volts **and its Jacobian** J (mm/V): each iteration solves the constrained least-squares step of
  the local model ``u + J (V - V_k)`` inside a trust region and corrects J by Broyden's rank-one
  update after the measured step (:func:`metatwin.control.broyden.broyden_update`); one iteration
  is one measured evaluation;
- ``experiment`` (:func:`slsqp_frame`): the paper's SLSQP on measured losses with the 3-point
  finite-difference Jacobian (2P probes an iteration), warm from the last frame's volts.

**Stopping rule** (paper: "the target descent Delta f ~ 0.08", "<= 3 iterations"): a frame starts
with one measured evaluation at the warm start, whose loss against the new target is ``f_start``;
it stops at the first point with ``f <= descent * f_start``, or a max |e| below ``tolerance``
(fraction of L: the shape is already there, within what the cameras resolve), or after
``max_iterations`` iterations. The first frame (the hand at rest) starts from the sample's 0 V
shape (every port at mid-range: no current, the same flat shape, away from the bounds) with the
paper's static rule instead: ``f <= stop_fraction * f_start`` within the static loops' own budget
(``experiment.max_iterations``, ``broyden.max_evaluations``), no 3-iteration cap.

A frame ends on its best measured point; if the plant last held another one, the best volts are
applied again so the next frame starts from them.

**Lag** (ms): from the hand's capture to the sample holding the frame's final shape: the wall time
from the capture to the moment the frame's final volts were (last) applied, plus the device's
response time ``response_ms`` (on the twin and HIL the apply settles the statics at once, so the
device's mechanical response is added; on the rig the backend's settle pause is in the wall
time already, and ``response_ms`` is 0).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize as so
from numpy.typing import NDArray

from metatwin.control.broyden import BroydenConfig, broyden_update
from metatwin.control.coupling import LinearModel
from metatwin.control.evaluate import Evaluation, MeasuredPlant, Sink
from metatwin.control.experiment import ExperimentConfig, central_pair, loss_scale_from
from metatwin.control.feasible import FeasibleSet
from metatwin.control.inverse import solve_inverse
from metatwin.control.measurement import Measure, Reading
from metatwin.control.tracking.hands import HandFrame
from metatwin.control.tracking.palm import PalmMapping, PalmMeasure, PalmReading
from metatwin.core.backend import Backend, Frame, Limits

__all__ = ["FrameResult", "FrameRule", "StampedBackend", "broyden_frame", "slsqp_frame", "track"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class FrameRule:
    """When a frame is done: ``f <= fraction * f_start``, max |e| <= ``tolerance`` (fraction of
    L; 0: off), or ``max_iterations`` iterations."""

    fraction: float
    tolerance: float
    max_iterations: int

    def done(self, ev: Evaluation, f_start: float) -> str:
        """Why the frame may stop at ``ev`` ("" when it may not)."""
        if ev.loss <= self.fraction * f_start:
            return f"f = {ev.loss:.3g} <= {self.fraction:g} f_start"
        if ev.max_abs_error <= self.tolerance:
            return f"max |e| {100 * ev.max_abs_error:.2f}% <= {100 * self.tolerance:.2f}% L"
        return ""


@dataclass(frozen=True)
class FrameOutcome:
    """What a frame's loop reached: its ``best`` evaluation, the iterations, the measured
    evaluations, why it stopped, and the loss at its start."""

    best: Evaluation
    iterations: int
    evaluations: int
    stop_reason: str
    f_start: float


class _Stop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def broyden_frame(plant: MeasuredPlant, jac_mm_per_v: F64, model: LinearModel, x0: F64, rule: FrameRule,
                  config: BroydenConfig) -> tuple[FrameOutcome, F64]:
    """One frame of the Jacobian-update loop from ``x0`` (P,) (V) with the Jacobian
    ``jac_mm_per_v`` (K, P) (mm/V) of the last frame; returns the outcome and the updated
    Jacobian for the next frame."""
    jac = np.array(jac_mm_per_v, dtype=float)
    cur = plant.evaluate(x0, kind="iterate")
    f_start = cur.loss
    trust, it = config.trust_v, 0
    reason = rule.done(cur, f_start)
    while not reason:
        if it >= rule.max_iterations:
            reason = f"{rule.max_iterations} iterations"
            break
        local = LinearModel(model.sample_name, jac, cur.applied_v, np.where(cur.valid, cur.dz_mm, 0.0))
        step = solve_inverse(local, plant.target_mm, plant.length_mm, plant.feasible, mask=cur.valid,
                             lower_v=cur.applied_v - trust, upper_v=cur.applied_v + trust, prior_v=cur.applied_v)
        if float(np.max(np.abs(step.volts - cur.applied_v))) < 0.5 * config.min_step_v:
            reason = "the local model sees no better feasible point"
            break
        new = plant.evaluate(step.volts, kind="iterate")
        it += 1
        dv = new.applied_v - cur.applied_v
        if float(np.linalg.norm(dv)) >= config.min_step_v:
            jac = broyden_update(jac, dv, new.dz_mm - cur.dz_mm, cur.valid & new.valid)
        if new.loss < cur.loss:
            cur = new
            trust = min(2.0 * trust, 4.0)
        else:
            trust = max(0.5 * trust, config.min_trust_v)
        reason = rule.done(cur, f_start)
    return FrameOutcome(cur, it, plant.n_evaluations, reason, f_start), jac


def slsqp_frame(plant: MeasuredPlant, x0: F64, rule: FrameRule, config: ExperimentConfig) -> FrameOutcome:
    """One frame of the paper's measured SLSQP from ``x0`` (P,) (V): the 3-point measured
    gradient (2P probes) is an iteration; the loss is scaled as in
    :func:`metatwin.control.experiment.run_experiment`."""
    fs = plant.feasible
    cache: dict[bytes, Evaluation] = {}
    grads: dict[bytes, F64] = {}
    n_jac = 0
    f_start = float("nan")

    def at(x: F64) -> Evaluation:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in cache:
            ev = plant.evaluate(x, kind="iterate")
            cache[key] = ev
            why = rule.done(ev, f_start if np.isfinite(f_start) else ev.loss)
            if np.isfinite(f_start) and why:
                raise _Stop(why)
        return cache[key]

    def grad(x: F64) -> F64:
        nonlocal n_jac
        key = np.asarray(x, dtype=float).tobytes()
        if key in grads:
            return grads[key]
        if n_jac >= rule.max_iterations:
            raise _Stop(f"{rule.max_iterations} iterations")
        n_jac += 1
        g = np.empty(x.size)
        for j in range(x.size):
            a, b = central_pair(np.asarray(x, dtype=float), j, config.fd_step_v, fs.lower_v, fs.upper_v)
            ea, eb = plant.evaluate(a, kind="probe"), plant.evaluate(b, kind="probe")
            dv = eb.applied_v[j] - ea.applied_v[j]
            g[j] = (eb.loss - ea.loss) / dv if abs(dv) > 1e-9 else 0.0
        grads[key] = g
        return g

    start = fs.project(np.asarray(x0, dtype=float))
    first = at(start)
    f_start = first.loss
    reason = rule.done(first, f_start)
    if not reason:
        try:
            scale = config.loss_scale or loss_scale_from(first.loss, grad(start))
            res = so.minimize(lambda x: scale * at(x).loss, start, jac=lambda x: scale * grad(x), method="SLSQP",
                              bounds=fs.bounds(), constraints=fs.slsqp_constraints(),
                              options={"maxiter": rule.max_iterations + 1, "ftol": 1e-12 * scale * max(f_start, 1e-12)})
            reason = f"SLSQP: {res.message}"
        except _Stop as stop:
            reason = stop.reason
    return FrameOutcome(plant.best("iterate"), n_jac, plant.n_evaluations, reason, f_start)


class StampedBackend:
    """A backend that notes when each command was applied (``time.perf_counter``, s), so that the
    lag can name the instant the frame's final volts reached the device."""

    def __init__(self, inner: Backend) -> None:
        self.inner = inner
        self.applied: list[tuple[float, F64]] = []

    @property
    def n_ports(self) -> int:
        return self.inner.n_ports

    @property
    def limits(self) -> Limits:
        return self.inner.limits

    def apply(self, volts: F64) -> F64:
        out = np.asarray(self.inner.apply(volts), dtype=float)
        self.applied.append((time.perf_counter(), out.copy()))
        return out

    def capture(self) -> Frame:
        return self.inner.capture()

    def reset(self) -> None:
        self.inner.reset()

    def close(self) -> None:
        self.inner.close()

    def __enter__(self) -> StampedBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def held_since(self, volts: F64) -> float:
        """When the device last started holding ``volts`` (s; the last apply of them with no
        other command since); NaN if it does not hold them."""
        if not self.applied or not np.allclose(self.applied[-1][1], volts, atol=1e-12):
            return float("nan")
        t = self.applied[-1][0]
        for when, v in reversed(self.applied):
            if not np.allclose(v, volts, atol=1e-12):
                break
            t = when
        return t


@dataclass(frozen=True)
class FrameResult:
    """One tracking frame: gesture, hand time ``t_s`` (s), iterations and measured evaluations,
    max |e| and RMS e against the frame's target (fractions of L, over the nodes with a target),
    wall time from the hand's capture to the frame's end (s), lag (ms), the markers lost (names),
    and the frame's target (mm), best volts (V), palm reading and reachability."""

    gesture: str
    t_s: float
    iterations: int
    evaluations: int
    max_abs_error: float
    rms_error: float
    wall_s: float
    lag_ms: float
    lost_markers: tuple[str, ...]
    stop_reason: str
    f_start: float
    loss: float
    target_mm: F64
    volts: F64
    best_feasible_max_error: float
    clipped: int
    true_max_abs_error: float | None = None
    palm: PalmReading | None = field(default=None, repr=False)

    def row(self) -> dict[str, Any]:
        """The summary's ``frames`` entry (JSON-ready)."""
        out: dict[str, Any] = {
            "gesture": self.gesture, "t_s": self.t_s, "iterations": self.iterations,
            "evaluations": self.evaluations, "max_abs_error": self.max_abs_error, "rms_error": self.rms_error,
            "wall_s": self.wall_s, "lag_ms": self.lag_ms, "lost_markers": list(self.lost_markers),
            "stop_reason": self.stop_reason, "f_start": self.f_start, "loss": self.loss,
            "target_peak_mm": float(np.max(np.abs(self.target_mm))),
            "best_feasible_max_error": self.best_feasible_max_error, "clipped_targets": self.clipped,
            "volts": self.volts.tolist(),
        }
        if self.true_max_abs_error is not None:
            out["true_max_abs_error"] = self.true_max_abs_error
        return out


def _masked(measure: Measure, keep: NDArray[np.bool_]) -> Measure:
    """``measure`` with the nodes outside ``keep`` (K,) marked invalid: no target, no loss."""

    def _m(frame: Frame) -> Reading:
        r = measure(frame)
        return Reading(np.asarray(r.dz_mm, dtype=float), np.asarray(r.valid, dtype=bool) & keep)

    return _m


def track(hand_frames: Iterable[HandFrame], palm: PalmMeasure, mapping: PalmMapping, plant: StampedBackend,
          measure: Measure, model: LinearModel, feasible: FeasibleSet, length_mm: float, node_names: tuple[str, ...],
          *, controller: str, rule: FrameRule, first_rule: FrameRule, experiment: ExperimentConfig,
          broyden: BroydenConfig, response_ms: float, sink: Sink | None = None,
          on_frame: Callable[[HandFrame, PalmReading, F64, NDArray[np.bool_]], None] | None = None,
          on_result: Callable[[HandFrame, FrameResult], None] | None = None) -> list[FrameResult]:
    """Track the hand: per frame of ``hand_frames``, measure the palm (``palm``), map it to a
    target (``mapping``), run the frame's loop (``controller``: ``broyden`` or ``experiment``) on
    ``plant`` through ``measure``, warm from the last frame (module doc). ``on_frame(hand_frame,
    palm_reading, target, has_target)`` runs before the frame's loop, ``on_result`` after it;
    ``sink`` receives every evaluation (numbered across the whole run)."""
    results: list[FrameResult] = []
    volts = feasible.centre_v
    jac = model.c_mm_per_v.copy()
    count = 0

    def numbered(name: str, ev: Evaluation, frame: Frame) -> None:
        if sink is not None:
            sink(name, dataclasses.replace(ev, index=count + ev.index), frame)

    for k, hf in enumerate(hand_frames):
        reading = palm(hf.frame)
        target, has_target, clipped = mapping.targets(reading)
        if on_frame is not None:
            on_frame(hf, reading, target, has_target)
        if not has_target.any():  # no palm marker seen: nothing to track, the sample holds its shape
            nan = float("nan")
            res = FrameResult(hf.gesture, hf.t_s, 0, 0, nan, nan, time.perf_counter() - hf.wall_s, nan,
                              tuple(node_names), "every palm marker lost: the sample holds its shape", nan, nan,
                              target, volts.copy(), nan, 0, None, reading)
            results.append(res)
            if on_result is not None:
                on_result(hf, res)
            continue
        frame_rule = first_rule if k == 0 else rule
        mp = MeasuredPlant(plant, _masked(measure, has_target), feasible, target, length_mm, name="tracking",
                           sink=numbered)
        if controller == "broyden":
            out, jac = broyden_frame(mp, jac, model, volts, frame_rule, broyden)
        else:
            out = slsqp_frame(mp, volts, frame_rule, experiment)
        count += mp.n_evaluations
        best = out.best
        if plant.applied and not np.allclose(plant.applied[-1][1], best.applied_v, atol=1e-12):
            plant.apply(best.applied_v)  # the device holds the frame's best shape into the next frame
        end = time.perf_counter()
        held = plant.held_since(best.applied_v)
        lag_ms = 1e3 * ((held if np.isfinite(held) else end) - hf.wall_s) + response_ms
        volts = np.asarray(best.applied_v, dtype=float)
        bf = solve_inverse(model, target, length_mm, feasible, mask=has_target).max_abs_error
        true = None
        if best.truth_dz_mm is not None and has_target.any():
            e = (best.truth_dz_mm - target)[has_target] / length_mm
            true = float(np.max(np.abs(e)))
        res = FrameResult(
            hf.gesture, hf.t_s, out.iterations, out.evaluations, best.max_abs_error, best.rms_error,
            end - hf.wall_s, lag_ms, tuple(node_names[i] for i in reading.lost), out.stop_reason, out.f_start,
            best.loss, target, volts, float(bf), int(np.count_nonzero(clipped)), true, reading,
        )
        results.append(res)
        if on_result is not None:
            on_result(hf, res)
    return results
