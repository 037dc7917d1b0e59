"""The experiment-driven (self-evolving) loop of the paper, and the hybrid start.

SciPy's SLSQP minimises the *measured* loss ``f(V)``: every value it asks for is one evaluation on
the plant (project, apply, settle, capture, measure). Its Jacobian is a 3-point (central)
finite difference taken on the plant, 2P measured evaluations per iteration, with a step
``fd_step_v`` (default 0.05 V) far above the 12-bit quantisation (0.0015 V) and large enough for
the change in shape to stand out of the measurement noise. At a bound the pair is shifted inside
(``[hi - 2h, hi]``), so the count stays 2P. With the line-search point, one iteration costs
2P + 1 evaluations (33 for a 4x4), as in the paper's supplementary note.

Scaling: SLSQP's quasi-Newton Hessian starts as the identity, while this loss (fractions of L,
squared) curves by only ~1e-3 per V^2, so unscaled SLSQP's first steps are ~1e-4 V and it creeps
(on the twin's 4x4 it has not converged after 15 iterations). The loop therefore minimises
``s f`` with ``s = 2 f(x0) / |grad f(x0)|^2`` measured at the start (the inverse curvature along
the gradient of a quadratic whose minimum is 0), which costs no extra evaluation: the start's
Jacobian is SLSQP's first. ``loss_scale`` fixes ``s`` instead. The stopping rule uses ``f``.

Stopping rule (paper, Methods): ``f <= stop_fraction * f(0)`` at a point SLSQP chose, with
``f(0) = sum (u*/L)^2`` the loss of the flat, unactuated surface, or ``max_iterations`` Jacobians.
The answer is the best measured iterate. The hybrid is the same loop started from the
model-driven voltages.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so
from numpy.typing import NDArray

from metatwin.control.evaluate import Evaluation, MeasuredPlant
from metatwin.core.errors import ConfigError


@dataclass(frozen=True)
class ExperimentConfig:
    """``max_iterations`` SLSQP iterations (Jacobians); stop at ``stop_fraction * f(0)``;
    finite-difference step ``fd_step_v`` (V); SLSQP minimises ``loss_scale * f`` (V^2; 0: the
    measured ``2 f / |grad f|^2`` at the start, see :func:`loss_scale_from`); ``workers``: processes
    measuring an iteration's probes on the twin (0: the machine's cores, at most 4; 1: one after
    the other on the plant; see :mod:`metatwin.control.probes`)."""

    max_iterations: int = 15
    stop_fraction: float = 0.005
    fd_step_v: float = 0.05
    loss_scale: float = 0.0
    workers: int = 0

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ConfigError(f"experiment.max_iterations must be >= 1, got {self.max_iterations}")
        if not 0.0 < self.stop_fraction < 1.0:
            raise ConfigError(f"experiment.stop_fraction must be in (0, 1), got {self.stop_fraction}")
        if not 0.0 < self.fd_step_v <= 0.5:
            raise ConfigError(f"experiment.fd_step_v must be in (0, 0.5] V, got {self.fd_step_v}")
        if not 0 <= self.workers <= 64:
            raise ConfigError(f"experiment.workers must be in 0..64 (0: the machine's cores), got {self.workers}")
        if not (self.loss_scale >= 0.0 and np.isfinite(self.loss_scale)):
            raise ConfigError(f"experiment.loss_scale must be >= 0 (0: measured at the start), got {self.loss_scale}")


@dataclass(frozen=True)
class LoopResult:
    """What one controller reached: the best measured ``final`` evaluation and its costs."""

    controller: str
    final: Evaluation
    iterations: int
    evaluations: int
    wall_s: float
    stop_reason: str


class _Stop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def flat_loss(target_mm: NDArray[np.float64], length_mm: float) -> float:
    """``f(0) = sum (u*_i / L)^2``: the loss of the flat surface (no voltage difference, no force)."""
    return float(np.sum((np.asarray(target_mm) / length_mm) ** 2))


def central_pair(x: NDArray[np.float64], j: int, h: float, lo: float, hi: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The two probe points for port ``j``: ``x -+ h e_j``, shifted inside ``[lo, hi]``."""
    a, b = x.copy(), x.copy()
    left, right = x[j] - h, x[j] + h
    if right > hi:
        left, right = hi - 2 * h, hi
    elif left < lo:
        left, right = lo, lo + 2 * h
    a[j], b[j] = left, right
    return a, b


def loss_scale_from(loss: float, grad: NDArray[np.float64]) -> float:
    """``2 f / |g|^2`` (V^2): the inverse curvature along the gradient of a quadratic loss whose
    minimum is 0. SLSQP minimising ``f`` times this starts with a Hessian of the right size."""
    g2 = float(grad @ grad)
    if not (loss > 0 and g2 > 0 and np.isfinite(g2)):
        return 1.0
    return 2.0 * loss / g2


def run_experiment(plant: MeasuredPlant, x0: NDArray[np.float64], config: ExperimentConfig,
                   *, controller: str = "experiment") -> LoopResult:
    """SLSQP on measured losses from ``x0`` (P,) (V) until the stopping rule; see module doc."""
    t0 = time.perf_counter()
    fs = plant.feasible
    f_stop = config.stop_fraction * flat_loss(plant.target_mm, plant.length_mm)
    n_jac = 0
    cache: dict[bytes, Evaluation] = {}
    grads: dict[bytes, NDArray[np.float64]] = {}

    def at(x: NDArray[np.float64]) -> Evaluation:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in cache:
            ev = plant.evaluate(x, kind="iterate")
            cache[key] = ev
            if ev.loss <= f_stop:
                raise _Stop(f"f = {ev.loss:.3g} <= {config.stop_fraction} f(0)")
        return cache[key]

    def measured_grad(x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Unscaled 3-point finite-difference gradient (1 / V), 2P measured probes, one iteration."""
        nonlocal n_jac
        key = np.asarray(x, dtype=float).tobytes()
        if key in grads:
            return grads[key]
        if n_jac >= config.max_iterations:
            raise _Stop(f"{config.max_iterations} iterations")
        n_jac += 1
        grad = np.empty(x.size)
        pairs = [central_pair(np.asarray(x, dtype=float), j, config.fd_step_v, fs.lower_v, fs.upper_v)
                 for j in range(x.size)]
        evs = plant.evaluate_many(pairs, kind="probe")  # in parallel where the plant has a probe pool
        for j in range(x.size):
            ea, eb = evs[2 * j], evs[2 * j + 1]
            dv = eb.applied_v[j] - ea.applied_v[j]
            grad[j] = (eb.loss - ea.loss) / dv if abs(dv) > 1e-9 else 0.0
        grads[key] = grad
        return grad

    reason = ""
    scale = config.loss_scale or 1.0
    try:
        start = fs.project(np.asarray(x0, dtype=float))
        first = at(start)
        if not config.loss_scale:
            scale = loss_scale_from(first.loss, measured_grad(start))
        res = so.minimize(lambda x: scale * at(x).loss, start, jac=lambda x: scale * measured_grad(x),
                          method="SLSQP", bounds=fs.bounds(), constraints=fs.slsqp_constraints(),
                          options={"maxiter": config.max_iterations + 1, "ftol": 1e-12 * scale * max(f_stop, 1e-12)})
        reason = f"SLSQP: {res.message}"
    except _Stop as stop:
        reason = stop.reason
    return LoopResult(controller, plant.best("iterate"), n_jac, plant.n_evaluations,
                      time.perf_counter() - t0, reason)
