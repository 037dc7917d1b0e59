"""``broyden``: a loop that reuses every measurement (beyond the paper).

The paper's loop re-measures a full finite-difference Jacobian (2P evaluations) at every
iteration and throws it away. Here the Jacobian of the shape, ``J`` (K, P) mm/V, starts as the
model's ``C`` and is corrected after each measured step by Broyden's rank-one update

    J <- J + (du - J dv) dv^T / (dv^T dv)

(rows of nodes invalid at either end are left alone; steps shorter than ``min_step_v`` teach
nothing above the noise and do not update). Each iteration solves the constrained least-squares
step of the local model ``u_k + J (V - V_k)`` with the model-driven solver (same bounds and
current limit), inside a trust region of half-width ``trust_v`` (V) that doubles after a step
that lowered the loss and halves after one that did not (the loop then stays at the better point).
One iteration = one measured evaluation. It starts from the model-driven answer, so its first
evaluation is the model's shape, and stops on the paper's rule ``f <= stop_fraction f(0)`` or
after ``max_evaluations``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from metatwin.control.coupling import LinearModel
from metatwin.control.evaluate import Evaluation, MeasuredPlant
from metatwin.control.experiment import LoopResult, flat_loss
from metatwin.control.inverse import solve_inverse
from metatwin.core.errors import ConfigError


@dataclass(frozen=True)
class BroydenConfig:
    """Stop at ``stop_fraction * f(0)`` or ``max_evaluations``; trust region ``trust_v`` (V)
    between ``min_trust_v`` and 4 V; updates need a step of at least ``min_step_v`` (V)."""

    max_evaluations: int = 10
    stop_fraction: float = 0.005
    trust_v: float = 1.0
    min_trust_v: float = 0.01
    min_step_v: float = 0.01

    def __post_init__(self) -> None:
        if self.max_evaluations < 2:
            raise ConfigError(f"broyden.max_evaluations must be >= 2, got {self.max_evaluations}")
        if not 0.0 < self.stop_fraction < 1.0:
            raise ConfigError(f"broyden.stop_fraction must be in (0, 1), got {self.stop_fraction}")
        if not 0.0 < self.min_trust_v <= self.trust_v:
            raise ConfigError(
                f"broyden.trust_v ({self.trust_v}) must be >= broyden.min_trust_v ({self.min_trust_v}) > 0"
            )
        if not self.min_step_v >= 0.0:
            raise ConfigError(f"broyden.min_step_v must be >= 0, got {self.min_step_v}")


def broyden_update(j_mm_per_v: np.ndarray, dv: np.ndarray, du: np.ndarray,
                   rows: np.ndarray) -> np.ndarray:
    """Rank-one secant correction of ``j`` (K, P) so that ``J dv = du`` on the rows ``rows`` (K,)."""
    out = j_mm_per_v.copy()
    denom = float(dv @ dv)
    if denom == 0.0:
        return out
    resid = du - j_mm_per_v @ dv
    out[rows] += np.outer(resid[rows], dv) / denom
    return out


def run_broyden(plant: MeasuredPlant, model: LinearModel, x0: np.ndarray, config: BroydenConfig,
                *, controller: str = "broyden") -> LoopResult:
    """Model-seeded, Broyden-corrected constrained Gauss-Newton loop from ``x0`` (P,) (V)."""
    t0 = time.perf_counter()
    f_stop = config.stop_fraction * flat_loss(plant.target_mm, plant.length_mm)
    jac = model.c_mm_per_v.copy()
    trust = config.trust_v
    cur: Evaluation = plant.evaluate(x0, kind="iterate")
    reason = f"{config.max_evaluations} evaluations"
    iterations = 0
    while True:
        if cur.loss <= f_stop:
            reason = f"f = {cur.loss:.3g} <= {config.stop_fraction} f(0)"
            break
        if plant.n_evaluations >= config.max_evaluations:
            break
        local = LinearModel(model.sample_name, jac, cur.applied_v, np.where(cur.valid, cur.dz_mm, 0.0))
        step = solve_inverse(local, plant.target_mm, plant.length_mm, plant.feasible, mask=cur.valid,
                             lower_v=cur.applied_v - trust, upper_v=cur.applied_v + trust,
                             prior_v=cur.applied_v)
        if float(np.max(np.abs(step.volts - cur.applied_v))) < 0.5 * config.min_step_v:
            reason = "the local model sees no better feasible point"
            break
        new = plant.evaluate(step.volts, kind="iterate")
        iterations += 1
        dv = new.applied_v - cur.applied_v
        if float(np.linalg.norm(dv)) >= config.min_step_v:
            jac = broyden_update(jac, dv, new.dz_mm - cur.dz_mm, cur.valid & new.valid)
        if new.loss < cur.loss:
            cur = new
            trust = min(2.0 * trust, 4.0)
        else:
            trust = max(0.5 * trust, config.min_trust_v)
    return LoopResult(controller, plant.best("iterate"), iterations, plant.n_evaluations,
                      time.perf_counter() - t0, reason)
