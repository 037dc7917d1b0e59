"""Planning a sequence and playing it in time on the device's clock or the wall clock.

**Plan** (:func:`plan`): per frame, the model-driven inverse (:func:`metatwin.control.inverse.solve_inverse`)
twice: alone, which gives the frame's reachability (``best_feasible_max_error``: the best the
coupling model finds within the limits), and with the term ``smooth_v_weight |V - V_prev|^2``
that keeps the volts from chattering between frames (warm from the previous frame's volts). The
run plans each frame for the target at its capture instant (one frame period after its switch)
when the lag is compensated (:mod:`metatwin.control.sequences.lag` then pre-shapes the volts
in time), else for the target at its switch.

**Closed mode** (:func:`correct`): each frame's volts are first corrected at rest from
measurements by the Broyden loop, seeded with the coupling model's C and started from the frame's
planned volts, at most ``evaluations_per_frame`` measured evaluations a frame.

**Static errors** (:func:`static_errors`): each frame's volts applied at rest, one after the
other: the twin's equilibrium under them (or, on the rig, the measured shape at rest) against the
frame's target, before any reshaping in time.

**Playback** (:func:`play`): the volts switch every frame period on the backend's clock
(:mod:`metatwin.control.sequences.clock`): the twin's (``apply_timed``/``advance``; with HIL every
switch travels the rig's code path first as a streamed frame, :class:`~metatwin.rig.hil.HilBackend`),
or the wall clock where the rig streams the schedule (:class:`~metatwin.core.backend.Streamed`).
The cameras capture once a frame, just before the next switch, through the measurement of the
run (the stereo pipeline or ground truth), and every capture is scored against the target at the
instant it was taken.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.broyden import BroydenConfig, run_broyden
from metatwin.control.coupling import LinearModel
from metatwin.control.evaluate import Evaluation, MeasuredPlant, Sink, score
from metatwin.control.feasible import FeasibleSet
from metatwin.control.inverse import solve_inverse
from metatwin.control.measurement import Measure
from metatwin.core.backend import Clocked

__all__ = ["FrameRecord", "Plan", "correct", "lag_ms", "plan", "play", "quantise_v", "static_errors"]

F64 = NDArray[np.float64]

#: the PWM's step (V): 12 bits over the channels' 0-6 V (Methods: ~0.0015 V)
QUANTUM_V = 6.0 / 4095


def quantise_v(volts: F64) -> F64:
    """Port volts rounded to the 12-bit PWM's step, as the rig applies them."""
    return np.round(np.asarray(volts, dtype=float) / QUANTUM_V) * QUANTUM_V


@dataclass(frozen=True)
class Plan:
    """The schedule: volts (T, P) to switch at the frames' times, the targets (T, K) (mm) they are
    planned for, and each frame's best feasible max |e| (fraction of L) for its own target."""

    volts: F64
    planned_for_mm: F64
    best_feasible_max_error: F64


def plan(model: LinearModel, frame_targets_mm: F64, aimed_targets_mm: F64, length_mm: float,
         feasible: FeasibleSet, smooth_v_weight: float) -> Plan:
    """See the module doc. ``frame_targets_mm`` (T, K): each frame's own target (reachability);
    ``aimed_targets_mm`` (T, K): what each frame's volts aim for (the frame's target, or the
    target at its capture instant with lag compensation)."""
    volts, best = [], []
    prev = feasible.centre_v
    for own, aim in zip(frame_targets_mm, aimed_targets_mm, strict=True):
        best.append(solve_inverse(model, own, length_mm, feasible).max_abs_error)
        if smooth_v_weight > 0:
            res = solve_inverse(model, aim, length_mm, feasible, prior_v=prev, reg=smooth_v_weight)
        else:
            res = solve_inverse(model, aim, length_mm, feasible)
        prev = np.asarray(res.volts, dtype=float)
        volts.append(prev)
    return Plan(np.asarray(volts), np.asarray(aimed_targets_mm, dtype=float), np.asarray(best))


#: closed mode's Broyden stops where the loss is this fraction of the flat shape's (the paper's
#: 0.005 lets a large frame, a drop filling the 1x8, stop at its first evaluation with 1-2% of L
#: left at a node: the frame's budget is there to be spent)
CLOSED_STOP_FRACTION = 1e-4


def correct(mp_for: Callable[[F64, int], MeasuredPlant], model: LinearModel, schedule: Plan,
            evaluations_per_frame: int) -> F64:
    """Closed mode: each frame's volts corrected at rest by the Broyden loop against the target
    its volts aim for (``mp_for(target_mm, frame)`` gives the measured plant for it), at most
    ``evaluations_per_frame`` evaluations a frame (fewer once the loss is CLOSED_STOP_FRACTION of
    the flat shape's), seeded with the model's C and started from the frame's planned volts.
    Returns the corrected volts (T, P)."""
    out = []
    cfg = BroydenConfig(max_evaluations=evaluations_per_frame, stop_fraction=CLOSED_STOP_FRACTION)
    for k, (v, aim) in enumerate(zip(schedule.volts, schedule.planned_for_mm, strict=True)):
        res = run_broyden(mp_for(aim, k), model, v, cfg, controller="closed")
        out.append(np.asarray(res.final.applied_v, dtype=float))
    return np.asarray(out)


@dataclass(frozen=True)
class FrameRecord:
    """One played frame: its switch time in the schedule ``t_s`` (s) and the instant it was
    switched ``switched_t_s``, the capture's instant ``capture_t_s`` and its scores against the
    target then (fractions of L), and, for the target at ``target_t_s`` that the frame's volts are
    planned for, the error of the static state under them (None where the backend knows no static
    state and none was measured) and the best feasible error."""

    t_s: float
    capture_t_s: float
    max_abs_error: float
    rms_error: float
    static_max_abs_error: float | None
    best_feasible_max_error: float
    measured_dz_mm: F64
    switched_t_s: float = 0.0
    target_t_s: float = 0.0


def static_errors(backend: Any, volts: F64, targets_mm: F64, length_mm: float, feasible: FeasibleSet,
                  measure: Measure, *, quantise: bool = False) -> F64:
    """(T,) max |e| (fraction of L) of the static state under each frame's volts (T, P) against
    its target (T, K), the frames applied at rest one after the other from the 0 V state: the
    twin's equilibrium where the backend knows it (:class:`~metatwin.core.backend.Clocked`:
    ``static_dz_mm``), else the measured shape at rest (``apply``, which waits for it to
    settle, then a capture)."""
    backend.reset()
    out = []
    for v, target in zip(volts, targets_mm, strict=True):
        safe = feasible.project(quantise_v(v) if quantise else v)
        backend.apply(safe)
        if isinstance(backend, Clocked):
            dz, valid = np.asarray(backend.static_dz_mm(), dtype=float), np.ones(len(target), dtype=bool)
        else:
            reading = measure(backend.capture())
            dz = np.asarray(reading.dz_mm, dtype=float)
            valid = np.asarray(reading.valid, dtype=bool) & np.isfinite(dz)
        out.append(score(dz, valid, np.asarray(target, dtype=float), length_mm)[2])
    backend.reset()
    return np.asarray(out)


def play(backend: Any, volts: F64, fps: float, measure: Measure, target_at: Callable[[float], F64],
         frame_targets_mm: F64, best_feasible: F64, length_mm: float, feasible: FeasibleSet, *,
         quantise: bool = False, sink: Sink | None = None, on_time: Callable[[float, F64], None] | None = None,
         static_max: F64 | None = None, target_times_s: F64 | None = None) -> tuple[list[FrameRecord], float]:
    """Play ``volts`` (T, P) on the backend's clock (:func:`~metatwin.control.sequences.clock.clock_for`:
    the device's own, or the wall clock where it streams); returns the frames and the wall time of
    the dynamics (s: on the device's clock the switches and the integration, captures and
    measurements excluded; on the wall clock the stream). ``target_at(t_s)``: the target (K,)
    (mm) at an instant, against which each capture is scored at the instant it was taken;
    ``on_time(t_s, target)`` is called before each frame is scored (the recording's time).
    ``frame_targets_mm`` (T, K) and ``target_times_s`` (T,) (default the switch times): the
    targets the frames' volts are planned for; ``static_max`` (T,): the static errors for them
    (:func:`static_errors`); without it they come from the device's static state under the
    played volts (None on the wall clock)."""
    from metatwin.control.sequences.clock import WallClock, clock_for

    clock = clock_for(backend, fps)
    n_frames = len(volts)
    aims = np.arange(n_frames) / fps if target_times_s is None else np.asarray(target_times_s, dtype=float)
    shots: list[tuple[int, F64, F64, float, float | None]] = []
    records: list[FrameRecord] = []

    def record(k: int, v: F64, applied: F64, frame: Any, t_switch: float, t_capture: float,
               smax: float | None) -> None:
        target = np.asarray(target_at(t_capture), dtype=float)
        if on_time is not None:
            on_time(t_capture, target)
        reading = measure(frame)
        dz = np.asarray(reading.dz_mm, dtype=float)
        valid = np.asarray(reading.valid, dtype=bool) & np.isfinite(dz)
        e, loss, emax, erms = score(dz, valid, target, length_mm)
        if sink is not None:
            truth = None if frame.truth_dz_mm is None else np.asarray(frame.truth_dz_mm, dtype=float)
            sink("sequence", Evaluation(k, "iterate", np.asarray(v, dtype=float), applied, dz, valid, e, loss,
                                        emax, erms, t_capture, truth), frame)
        records.append(FrameRecord(k / fps, t_capture, emax, erms, smax, float(best_feasible[k]), dz, t_switch,
                                   float(aims[k])))

    clock.start()
    try:
        for k, v in enumerate(volts):
            safe = feasible.project(quantise_v(v) if quantise else v)
            applied, t_switch = clock.switch_at(k / fps, safe)
            smax: float | None = None
            if static_max is not None:
                smax = float(static_max[k])
            else:
                static = clock.static_dz_mm()
                if static is not None:
                    smax = score(static, np.ones(len(static), dtype=bool), frame_targets_mm[k], length_mm)[2]
            if isinstance(clock, WallClock):
                clock.capture_at((k + 1) / fps)  # the camera thread takes it
                shots.append((k, np.asarray(v, dtype=float), applied, t_switch, smax))
            else:
                frame, t_capture = clock.capture_at((k + 1) / fps)
                record(k, v, applied, frame, t_switch, t_capture, smax)
    finally:
        clock.stop()
    if isinstance(clock, WallClock):  # the wall clock's shots, measured once the stream is over
        for (k, v, applied, t_switch, smax), (frame, t_capture) in zip(shots, clock.captures, strict=True):
            record(k, v, applied, frame, t_switch, t_capture, smax)
    return records, clock.dynamics_s


def lag_ms(records: list[FrameRecord], target_at: Callable[[float], F64], fps: float,
           max_ms: float = 200.0) -> float:
    """The delay (ms) that best aligns the measured shapes with the target: the shift ``tau`` that
    minimises ``sum_k |u_measured(t_k) - u*(t_k - tau)|^2`` over a grid of 1 ms (0 ... max_ms)."""
    taus = np.arange(0.0, max_ms + 0.5, 1.0)
    best, best_tau = np.inf, 0.0
    for tau in taus:
        err = 0.0
        for r in records:
            d = r.measured_dz_mm - target_at(r.capture_t_s - tau / 1e3)
            err += float(np.nansum(d**2))
        if err < best:
            best, best_tau = err, float(tau)
    return best_tau
