"""The optical task's loops: the model-driven answer, measured SLSQP (hybrid, experiment), the
Jacobian-update loop, and the constrained extremes of u5.

Every loop works on an :class:`~metatwin.control.optics.plant.OpticalPlant`, minimises the
paper's ``L = w_optic d + w_shape (u5 - u5*)^2`` (:mod:`metatwin.control.optics.loss`) and stops at
a point it chose where ``d <= stop_spot_mm`` and ``|u5 - u5*| <= stop_u5_mm`` (or its budget).

- **The linear models** (:class:`ResidualModel`): the spot difference ``D = D0 + G (V - v0)``
  (2, P), the tangent at mid-range (the flat state) of the model twin's traced beams
  (:func:`identify_spots`), and u5 from C's row. Stacked with the weights they give the residual ``r = (sqrt(w_optic) D,
  sqrt(w_shape) (u5 - u5*))``, whose squared norm ``w_optic d^2 + w_shape (u5 - u5*)^2`` vanishes
  where ``L`` does.
- ``model``: the feasible volts that minimise the model's ``|r|^2`` (the model-driven inverse),
  applied and measured once.
- ``hybrid`` / ``experiment`` (:func:`run_slsqp`): SLSQP on the measured ``L`` (the distance with
  its tip rounded over ``smooth_mm``), from the model's answer / from mid-range (flat). Its
  gradient is the measured one of the optical term (3-point finite differences of the spot
  difference on the plant, 2P probes of the top camera each iteration) and the linear model's of
  the shape term (C's row: the stereo measurement's noise would swamp a finite difference of u5).
  SLSQP minimises ``s L`` with ``s = L / |grad L|^2`` at the start (the step that zeroes a cone).
- ``broyden`` (:func:`run_broyden`): constrained Gauss-Newton steps on ``r`` inside a trust
  region, its Jacobian started from the models and corrected by a rank-one Broyden update after
  every measured step; one evaluation per iteration.
- **Extremes** (:func:`extreme_u5`): the highest and the lowest u5 with the spots overlapping:
  SLSQP maximising / minimising u5 subject to ``D = 0`` (on the model twin, forward
  differences), from an answer that overlaps them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so
from numpy.typing import NDArray

from metatwin.control.coupling import LinearModel
from metatwin.control.experiment import central_pair
from metatwin.control.feasible import FeasibleSet
from metatwin.control.inverse import solve_inverse
from metatwin.control.optics.config import OpticsConfig
from metatwin.control.optics.loss import loss_gradient, smoothed_loss
from metatwin.control.optics.plant import MISSING_PENALTY_MM, OpticalEvaluation, OpticalPlant
from metatwin.core.errors import ConfigError

__all__ = ["OpticalResult", "ResidualModel", "extreme_u5", "identify_spots", "model_answer", "residual",
           "run_broyden", "run_slsqp"]

F64 = NDArray[np.float64]
#: the extremes keep each beam's footprint this many beam radii inside its patch's edge, so that
#: the same volts on a plant a little off the model twin still light the whole beam
EDGE_MARGIN = 0.25


@dataclass(frozen=True)
class OpticalResult:
    """What a loop reached: its best chosen ``final`` evaluation and its costs."""

    controller: str
    final: OpticalEvaluation
    iterations: int
    evaluations: int
    wall_s: float
    stop_reason: str


@dataclass(frozen=True)
class ResidualModel:
    """The linear model of the residual: ``D(V) = d0 + G (V - v0)`` (mm; G (2, P) mm/V) and
    ``u5(V) = u0 + c5 (V - v0)`` (mm; c5 (P,) mm/V)."""

    v0_v: F64
    d0_mm: F64
    g_mm_per_v: F64
    u0_mm: float
    c5_mm_per_v: F64

    def jacobian(self, cfg: OpticsConfig) -> F64:
        """(3, P) of the weighted residual ``r``."""
        s = cfg.settings
        return np.vstack([np.sqrt(s.w_optic) * self.g_mm_per_v, np.sqrt(s.w_shape) * self.c5_mm_per_v[None]])

    def predict(self, volts: F64, cfg: OpticsConfig) -> F64:
        """(3,) the weighted residual the model predicts at ``volts``."""
        dv = np.asarray(volts, dtype=float) - self.v0_v
        d = self.d0_mm + self.g_mm_per_v @ dv
        u5 = self.u0_mm + float(self.c5_mm_per_v @ dv)
        return residual(d, u5, cfg)


def residual(delta_mm: F64, u5_mm: float, cfg: OpticsConfig) -> F64:
    """(3,) ``(sqrt(w_optic) D, sqrt(w_shape) (u5 - u5*))``."""
    s = cfg.settings
    return np.r_[np.sqrt(s.w_optic) * np.asarray(delta_mm, dtype=float),
                 np.sqrt(s.w_shape) * (float(u5_mm) - s.u5_target_mm)]


def identify_spots(plant: OpticalPlant, feasible: FeasibleSet, step_v: float) -> tuple[F64, F64]:
    """``(D0 (2,), G (2, P))``: the spot difference at mid-range (the flat state) and its tangent,
    by central differences of ``step_v`` (V) read by ``plant`` (the model twin's traced beams)."""
    base = plant.evaluate(feasible.centre_v, kind="probe")
    if not base.found:
        raise ConfigError("optics: a beam misses its patch or the screen with the sample at rest; see the "
                          "[optics] lasers and screen")
    jac = spot_jacobian(plant, feasible.centre_v, base, step_v)
    return np.asarray(base.delta_mm), jac


def _stop(ev: OpticalEvaluation, cfg: OpticsConfig) -> bool:
    s = cfg.settings
    return bool(ev.found and np.isfinite(ev.u5_mm) and ev.spot_distance_mm <= s.stop_spot_mm
                and abs(ev.u5_mm - s.u5_target_mm) <= s.stop_u5_mm)


def _stop_text(ev: OpticalEvaluation) -> str:
    return f"d = {ev.spot_distance_mm:.3g} mm, u5 = {ev.u5_mm:.3f} mm: both within the stopping tolerances"


def model_answer(rm: ResidualModel, cfg: OpticsConfig, feasible: FeasibleSet) -> F64:
    """(P,) the feasible volts that minimise the linear models' ``|r|^2``."""
    lin = LinearModel("optics", rm.jacobian(cfg), rm.v0_v, rm.predict(rm.v0_v, cfg))
    return np.asarray(solve_inverse(lin, np.zeros(3), 1.0, feasible).volts)


class _Stop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def spot_jacobian(plant: OpticalPlant, x: F64, centre: OpticalEvaluation | None, step_v: float) -> F64:
    """(2, P) dD/dV (mm/V) by central differences around ``x`` (2P probes, shifted inside the
    bounds); a probe that loses a spot falls back on the one-sided difference with ``centre``."""
    fs = plant.feasible
    p = fs.n_ports
    jac = np.zeros((2, p))
    for j in range(p):
        a, b = central_pair(np.asarray(x, dtype=float), j, step_v, fs.lower_v, fs.upper_v)
        ea, eb = plant.evaluate(a, kind="probe"), plant.evaluate(b, kind="probe")
        pairs = [(ea, eb)]
        if centre is not None and centre.found:
            pairs += [(centre, eb), (ea, centre)]
        for lo, hi in pairs:
            dv = hi.applied_v[j] - lo.applied_v[j]
            if lo.found and hi.found and abs(dv) > 1e-9:
                jac[:, j] = (hi.delta_mm - lo.delta_mm) / dv
                break
    return jac


def _delta_or_penalty(ev: OpticalEvaluation) -> F64:
    return np.asarray(ev.delta_mm) if ev.found else np.array([MISSING_PENALTY_MM, 0.0])


def run_slsqp(plant: OpticalPlant, x0: F64, cfg: OpticsConfig, c5_mm_per_v: F64, *,
              controller: str) -> OpticalResult:
    """SLSQP on the measured loss from ``x0`` (P,) (V): see the module doc."""
    s = cfg.settings
    t0 = time.perf_counter()
    fs = plant.feasible
    n_jac = 0
    cache: dict[bytes, OpticalEvaluation] = {}
    grads: dict[bytes, F64] = {}

    def at(x: F64) -> OpticalEvaluation:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in cache:
            ev = plant.evaluate(x, kind="iterate")
            cache[key] = ev
            if _stop(ev, cfg):
                raise _Stop(_stop_text(ev))
        return cache[key]

    def value(x: F64) -> float:
        ev = at(x)
        u5 = ev.u5_mm if np.isfinite(ev.u5_mm) else s.u5_target_mm + MISSING_PENALTY_MM
        return smoothed_loss(_delta_or_penalty(ev), u5, s.u5_target_mm, s.w_optic, s.w_shape, s.smooth_mm)

    def grad(x: F64) -> F64:
        nonlocal n_jac
        key = np.asarray(x, dtype=float).tobytes()
        if key in grads:
            return grads[key]
        if n_jac >= s.max_iterations:
            raise _Stop(f"{s.max_iterations} iterations")
        n_jac += 1
        ev = at(x)
        jac = spot_jacobian(plant, x, ev, s.fd_step_v)
        u5 = ev.u5_mm if np.isfinite(ev.u5_mm) else s.u5_target_mm
        g = loss_gradient(_delta_or_penalty(ev), jac, u5, c5_mm_per_v, s.u5_target_mm, s.w_optic, s.w_shape,
                          s.smooth_mm)
        grads[key] = g
        return g

    reason = ""
    try:
        start = fs.project(np.asarray(x0, dtype=float))
        f0 = value(start)
        g0 = grad(start)
        scale = f0 / float(g0 @ g0) if float(g0 @ g0) > 0 and f0 > 0 else 1.0
        res = so.minimize(lambda x: scale * value(x), start, jac=lambda x: scale * grad(x), method="SLSQP",
                          bounds=fs.bounds(), constraints=fs.slsqp_constraints(),
                          options={"maxiter": s.max_iterations + 1, "ftol": 1e-14})
        reason = f"SLSQP: {res.message}"
    except _Stop as stop:
        reason = stop.reason
    return OpticalResult(controller, plant.best(), n_jac, plant.n_evaluations, time.perf_counter() - t0, reason)


def run_broyden(plant: OpticalPlant, rm: ResidualModel, x0: F64, cfg: OpticsConfig, *,
                controller: str = "broyden") -> OpticalResult:
    """Constrained Gauss-Newton on the residual with Broyden-updated Jacobian from ``x0`` (P,)."""
    s = cfg.settings
    t0 = time.perf_counter()
    jac = rm.jacobian(cfg)
    trust = s.trust_v
    cur = plant.evaluate(x0, kind="iterate")
    reason = f"{s.broyden_evaluations} evaluations"
    iterations = 0
    while True:
        if _stop(cur, cfg):
            reason = _stop_text(cur)
            break
        if plant.n_evaluations >= s.broyden_evaluations:
            break
        if not (cur.found and np.isfinite(cur.u5_mm)):
            reason = "the start has a spot or u5 missing: no residual to correct"
            break
        r_cur = residual(cur.delta_mm, cur.u5_mm, cfg)
        local = LinearModel("optics", jac, cur.applied_v, r_cur)
        step = solve_inverse(local, np.zeros(3), 1.0, plant.feasible, lower_v=cur.applied_v - trust,
                             upper_v=cur.applied_v + trust, prior_v=cur.applied_v)
        if float(np.max(np.abs(step.volts - cur.applied_v))) < 1e-4:
            reason = "the local model sees no better feasible point"
            break
        new = plant.evaluate(step.volts, kind="iterate")
        iterations += 1
        dv = new.applied_v - cur.applied_v
        if new.found and np.isfinite(new.u5_mm) and float(dv @ dv) > 0:
            dr = residual(new.delta_mm, new.u5_mm, cfg) - r_cur
            jac = jac + np.outer(dr - jac @ dv, dv) / float(dv @ dv)
        if new.found and new.loss < cur.loss:
            cur = new
            trust = min(2.0 * trust, 4.0)
        else:
            trust = max(0.5 * trust, 0.01)
    return OpticalResult(controller, plant.best(), iterations, plant.n_evaluations, time.perf_counter() - t0, reason)


@dataclass(frozen=True)
class Extreme:
    """The highest (``sign = +1``) or lowest (-1) u5 with the spots overlapping: the volts (P,),
    u5 (mm) and spot distance (mm) there, SLSQP's message and whether the spots are within
    ``overlap_tol_mm``; ``path``: the admissible points the search stepped through, start to end
    (the way to bring another twin or the device there along the same states)."""

    sign: int
    volts: F64
    u5_mm: float
    spot_distance_mm: float
    overlap: bool
    message: str
    path: tuple[F64, ...] = ()


def extreme_u5(plant: OpticalPlant, x0: F64, cfg: OpticsConfig, sign: int, max_iterations: int = 15) -> Extreme:
    """Maximise (``sign`` +1) or minimise (-1) u5 subject to ``D(V) = 0`` on ``plant`` (a twin read
    by its ground truth: every evaluation's ``truth_u5_mm`` and traced spots), from ``x0`` (P,).
    The spots must stay on the screen (two beam radii inside its edges) and each beam's footprint
    on its patch (``EDGE_MARGIN`` radii inside its edge): what the top camera can see and the
    patches can reflect. The start must meet
    that (the answer of a loop that overlapped the spots); each step is SLSQP inside a box of
    volts around the last admissible point (1 V at first; doubled, up to 2 V, after a step that
    stays admissible and raises / lowers u5, halved otherwise), at most ``max_iterations`` steps.
    If the start is not admissible the result says so (``overlap`` False)."""
    s = cfg.settings
    fs = plant.feasible
    h = s.fd_step_v
    screen = cfg.screen.rect()
    lim = np.array([screen.half_u_mm, screen.half_v_mm]) - 2.0 * cfg.radius_mm

    def point(x: F64) -> tuple[F64, F64]:
        """(the constraints' and objective's values: D (2), on-screen (8), margins (2), u5), applied V."""
        ev = plant.evaluate(x, kind="probe")
        sp = ev.spots
        spots = np.where(np.isfinite(sp.spots_mm), sp.spots_mm, MISSING_PENALTY_MM)
        margin = sp.truth_margin_mm if sp.truth_margin_mm is not None else np.zeros(2)
        margin = np.where(np.isfinite(margin), margin, -MISSING_PENALTY_MM) - EDGE_MARGIN * cfg.radius_mm
        inside = np.concatenate([lim - spots[0], lim + spots[0], lim - spots[1], lim + spots[1]])
        u5 = float(ev.truth_u5_mm) if ev.truth_u5_mm is not None else float("nan")
        return np.concatenate([_delta_or_penalty(ev), inside, margin, [u5]]), ev.applied_v

    values: dict[bytes, F64] = {}
    jacobians: dict[bytes, F64] = {}

    def value(x: F64) -> F64:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in values:
            values[key] = point(x)[0]
        return values[key]

    def jacobian(x: F64) -> F64:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in jacobians:
            jac = np.zeros((13, fs.n_ports))
            x_ = np.asarray(x, dtype=float)
            f0, v0 = point(x_)
            for j in range(fs.n_ports):  # forward differences (backward at the upper bound)
                b = x_.copy()
                b[j] = x_[j] + h if x_[j] + h <= fs.upper_v else x_[j] - h
                fb, vb = point(b)
                dv = vb[j] - v0[j]
                if abs(dv) > 1e-9:
                    jac[:, j] = (fb - f0) / dv
            jacobians[key] = jac
        return jacobians[key]

    cons = [{"type": "eq", "fun": lambda x: value(x)[0:2], "jac": lambda x: jacobian(x)[0:2]},
            {"type": "ineq", "fun": lambda x: value(x)[2:12], "jac": lambda x: jacobian(x)[2:12]},
            *fs.slsqp_constraints()]

    def admissible(f: F64) -> bool:
        return bool(np.linalg.norm(f[0:2]) <= s.overlap_tol_mm and np.all(f[2:12] >= -1e-6))

    # SLSQP inside a box around the last admissible point, grown after a step that stays
    # admissible and gains, shrunk otherwise: the spots' nonlinearity cannot lead it astray
    x = fs.project(np.asarray(x0, dtype=float))
    fx = value(x)
    box, message, steps = 1.0, "box below 0.02 V", 0
    path = [x.copy()]
    while steps < max_iterations and box >= 0.02:
        steps += 1
        b = fs.bounds(x - box, x + box)
        res = so.minimize(lambda v: -sign * value(v)[12], x, jac=lambda v: -sign * jacobian(v)[12], method="SLSQP",
                          bounds=b, constraints=cons, options={"maxiter": 10, "ftol": 1e-10})
        xn = fs.project(np.clip(np.asarray(res.x, dtype=float), b.lb, b.ub))
        fn = value(xn)
        gain = sign * (fn[12] - fx[12])
        if admissible(fn) and gain > 1e-4:
            x, fx = xn, fn
            path.append(x.copy())
            box = min(2.0 * box, 2.0)
        else:
            box *= 0.5
        if admissible(fn) and 0 <= gain <= 1e-4 and res.success:
            message = "converged: SLSQP gains nothing more inside the box"
            break
    else:
        message = f"{max_iterations} steps" if steps >= max_iterations else message
    dist = float(np.linalg.norm(fx[0:2]))
    return Extreme(sign, x, float(fx[12]), dist, admissible(fx), message, tuple(path))
