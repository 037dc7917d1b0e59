"""Planning a sequence and playing it in time on the twin.

**Plan** (:func:`plan`): per frame, the model-driven inverse (:func:`metatwin.control.inverse.solve_inverse`)
twice: alone, which gives the frame's reachability (``best_feasible_max_error``: the best the
coupling model finds within the limits), and with the term ``smooth_v_weight |V - V_prev|^2``
that keeps the volts from chattering between frames (warm from the previous frame's volts). With
``compensate_lag`` each frame's volts are planned for the target at the instant the frame's
capture is taken (one frame period after the switch, when the cameras and the schedule share the
rate), so the shape the cameras see is the one the target has then.

**Closed mode** (:func:`correct`): each frame's volts are first corrected at rest from
measurements by the Broyden loop, seeded with the coupling model's C and started from the frame's
planned volts, at most ``evaluations_per_frame`` measured evaluations a frame.

**Playback** (:func:`play`): the volts switch on the twin's clock every frame period
(:meth:`metatwin.twin.backend.TwinBackend.apply_timed`; with HIL they travel the rig's code path
first, :class:`~metatwin.rig.hil.HilBackend`); between switches the twin integrates
its dynamics (the corotational Newmark integrator); the cameras capture once a frame, just before
the next switch, through the measurement of the run (the stereo pipeline or ground truth), and
every capture is scored against the target at its instant. ``static_max_abs_error`` is the
error of the twin's equilibrium under the frame's volts against the frame's own target.
"""

from __future__ import annotations

import time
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
from metatwin.core.errors import ConfigError

__all__ = ["FrameRecord", "Plan", "correct", "lag_ms", "plan", "play", "quantise_v"]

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


def correct(mp_for: Callable[[F64, int], MeasuredPlant], model: LinearModel, schedule: Plan,
            evaluations_per_frame: int) -> F64:
    """Closed mode: each frame's volts corrected at rest by the Broyden loop against the target
    its volts aim for (``mp_for(target_mm, frame)`` gives the measured plant for it), at most
    ``evaluations_per_frame`` evaluations a frame, seeded with the model's C and started from
    the frame's planned volts. Returns the corrected volts (T, P)."""
    out = []
    cfg = BroydenConfig(max_evaluations=evaluations_per_frame)
    for k, (v, aim) in enumerate(zip(schedule.volts, schedule.planned_for_mm, strict=True)):
        res = run_broyden(mp_for(aim, k), model, v, cfg, controller="closed")
        out.append(np.asarray(res.final.applied_v, dtype=float))
    return np.asarray(out)


@dataclass(frozen=True)
class FrameRecord:
    """One played frame: its switch time ``t_s`` (s), the capture's instant ``capture_t_s`` and
    its scores against the target then (fractions of L), and the static equilibrium's max |e|
    against the frame's own target."""

    t_s: float
    capture_t_s: float
    max_abs_error: float
    rms_error: float
    static_max_abs_error: float
    best_feasible_max_error: float
    measured_dz_mm: F64


def play(twin: Any, volts: F64, fps: float, measure: Measure, target_at: Callable[[float], F64],
         frame_targets_mm: F64, best_feasible: F64, length_mm: float, feasible: FeasibleSet, *,
         quantise: bool = False, sink: Sink | None = None, on_time: Callable[[float, F64], None] | None = None
         ) -> tuple[list[FrameRecord], float]:
    """Play ``volts`` (T, P) on the twin's clock (see the module doc); returns the frames and the
    wall time of the dynamics (s: the switches and the integration, captures and measurements
    excluded). ``target_at(t_s)``: the target (K,) (mm) at an instant; ``on_time(t_s, target)``
    is called before each capture (the recording's time)."""
    if not isinstance(twin, Clocked):
        raise ConfigError("a sequence plays on a clocked backend: the twin (--backend twin) or HIL (--backend hil)")
    period_ms = 1000.0 / fps
    records: list[FrameRecord] = []
    dynamics_s = 0.0
    twin.reset()
    for k, v in enumerate(volts):
        safe = feasible.project(quantise_v(v) if quantise else v)
        t0 = time.perf_counter()
        applied = np.asarray(twin.apply_timed(safe), dtype=float)
        static = np.asarray(twin.static_dz_mm(), dtype=float)
        twin.advance(period_ms)
        dynamics_s += time.perf_counter() - t0
        t_switch, t_capture = k / fps, (k + 1) / fps
        target = np.asarray(target_at(t_capture), dtype=float)
        if on_time is not None:
            on_time(t_capture, target)
        frame = twin.capture()
        reading = measure(frame)
        dz = np.asarray(reading.dz_mm, dtype=float)
        valid = np.asarray(reading.valid, dtype=bool) & np.isfinite(dz)
        e, loss, emax, erms = score(dz, valid, target, length_mm)
        _, _, smax, _ = score(static, np.ones_like(valid), frame_targets_mm[k], length_mm)
        if sink is not None:
            truth = None if frame.truth_dz_mm is None else np.asarray(frame.truth_dz_mm, dtype=float)
            sink("sequence", Evaluation(k, "iterate", np.asarray(v, dtype=float), applied, dz, valid, e, loss,
                                        emax, erms, t_capture, truth), frame)
        records.append(FrameRecord(t_switch, t_capture, emax, erms, smax, float(best_feasible[k]), dz))
    return records, dynamics_s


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
