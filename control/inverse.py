"""Model-driven inverse design: the port voltages whose predicted shape is nearest a target.

Minimise ``f(V) = sum_i m_i e_i(V)**2 + reg * |V - prior|**2`` with
``e(V) = (u0 + C (V - v0) - u*) / L`` (fractions of L, ``m`` the node mask), over the voltage box
and ``|A V| <= I_max`` (the resistor network's beam currents), by SLSQP with the analytic
gradient ``2 G^T (G V + b) + 2 reg (V - prior)`` and constant linear-constraint Jacobians.
``iterations`` is SLSQP's count: 0 when the bounded least-squares start already meets the current
limit (it is then the optimum, and SLSQP is skipped).

The tiny ``reg`` (default 1e-8 per V^2) only picks one answer out of the flat directions of C
(all ports shifted together change nothing): the one nearest ``prior`` (mid-range by default),
which carries the least current. SLSQP starts from the bounded least-squares solution (BVLS) shrunk
into the feasible set, which is the answer itself whenever the current limit is inactive.

An unreachable target still returns the best feasible answer, with ``reachable = False`` and a
message saying how far (max |e| and RMS of the predicted shape) it stays.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so
from numpy.typing import NDArray

from metatwin.control.coupling import LinearModel
from metatwin.control.feasible import FeasibleSet
from metatwin.core.errors import ConfigError


@dataclass(frozen=True)
class InverseResult:
    """``volts`` (P,) V; ``predicted_mm`` (K,); ``errors`` (K,) predicted, fractions of L."""

    volts: NDArray[np.float64]
    predicted_mm: NDArray[np.float64]
    errors: NDArray[np.float64]
    loss: float
    max_abs_error: float
    rms_error: float
    iterations: int
    reachable: bool
    message: str
    wall_s: float


@dataclass(frozen=True)
class Quadratic:
    """``f(V) = |G V + b|^2 + reg |V - prior|^2`` in its normal-equation form."""

    h: NDArray[np.float64]  # (P, P) G^T G + reg I
    g: NDArray[np.float64]  # (P,) G^T b - reg prior
    c: float  # b^T b + reg prior^T prior

    def value(self, v: NDArray[np.float64]) -> float:
        return float(v @ self.h @ v + 2.0 * self.g @ v + self.c)

    def grad(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(2.0 * (self.h @ v + self.g))


def build_quadratic(model: LinearModel, target_mm: NDArray[np.float64], length_mm: float, *,
                    mask: NDArray[np.bool_] | None = None, prior_v: NDArray[np.float64] | None = None,
                    reg: float = 1e-8) -> tuple[Quadratic, NDArray[np.float64], NDArray[np.float64]]:
    """The quadratic loss, and ``G`` (K', P), ``b`` (K',) of its residual ``G V + b`` (masked rows)."""
    t = np.asarray(target_mm, dtype=float)
    if t.shape != (model.n_nodes,):
        raise ConfigError(f"target: expected {model.n_nodes} node displacements, got shape {t.shape}")
    m = np.ones(model.n_nodes, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    gm = model.c_mm_per_v[m] / length_mm
    b = (model.u0_mm[m] - model.c_mm_per_v[m] @ model.v0_v - t[m]) / length_mm
    prior = np.full(model.n_ports, 2.0) if prior_v is None else np.asarray(prior_v, dtype=float)
    h = gm.T @ gm + reg * np.eye(model.n_ports)
    g = gm.T @ b - reg * prior
    return Quadratic(h, g, float(b @ b + reg * prior @ prior)), gm, b


def solve_inverse(model: LinearModel, target_mm: NDArray[np.float64], length_mm: float,
                  feasible: FeasibleSet, *, mask: NDArray[np.bool_] | None = None,
                  lower_v: NDArray[np.float64] | None = None, upper_v: NDArray[np.float64] | None = None,
                  prior_v: NDArray[np.float64] | None = None, x0: NDArray[np.float64] | None = None,
                  reg: float = 1e-8, reach_tol: float = 1e-3, maxiter: int = 10_000) -> InverseResult:
    """Best feasible voltages for ``target_mm`` (K,) under ``model``.

    ``lower_v``/``upper_v`` (P,) tighten the box (a trust region); ``mask`` (K,) leaves nodes out;
    ``reach_tol`` is the predicted max |e| (fraction of L) below which the target counts as reached.
    """
    t_start = time.perf_counter()
    prior = feasible.centre_v if prior_v is None else np.asarray(prior_v, dtype=float)
    quad, gm, b = build_quadratic(model, target_mm, length_mm, mask=mask, prior_v=prior, reg=reg)
    bounds = feasible.bounds(lower_v, upper_v)
    v: NDArray[np.float64] | None = None
    nit = 0
    if x0 is None:
        # bounded least squares (BVLS) of the same loss: the optimum over the box. When it also
        # meets the current limit it is the optimum over the feasible set (a subset of the box)
        # and no SLSQP is needed; otherwise SLSQP starts from it shrunk onto the current limit
        r = np.sqrt(reg)
        aug = np.vstack([gm, r * np.eye(model.n_ports)])
        rhs = np.concatenate([-b, r * prior])
        x0 = so.lsq_linear(aug, rhs, bounds=(bounds.lb, bounds.ub), method="bvls").x
        if feasible.is_feasible(np.asarray(x0, dtype=float)):
            v = np.clip(np.asarray(x0, dtype=float), bounds.lb, bounds.ub)
    if v is None:
        start = feasible.shrink(np.clip(np.asarray(x0, dtype=float), bounds.lb, bounds.ub))
        res = so.minimize(quad.value, start, jac=quad.grad, method="SLSQP", bounds=bounds,
                          constraints=feasible.slsqp_constraints(),
                          options={"maxiter": maxiter, "ftol": 1e-16})
        nit = int(res.nit)
        v = np.clip(np.asarray(res.x, dtype=float), bounds.lb, bounds.ub)
        if not feasible.is_feasible(v):
            v = feasible.shrink(v)
        if quad.value(v) > quad.value(start):
            v = start  # SLSQP should never lose to its start; keep the better feasible point
    pred = model.predict_mm(v)
    m = np.ones(model.n_nodes, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    e = (pred - np.asarray(target_mm, dtype=float)) / length_mm
    em = e[m]
    emax = float(np.max(np.abs(em)))
    erms = float(np.sqrt(np.mean(em**2)))
    reachable = emax <= reach_tol
    msg = ("target reached by the model" if reachable else
           f"target unreachable within the limits: the best feasible answer leaves max |e| = "
           f"{100 * emax:.2f}% of L (RMS {100 * erms:.2f}%)")
    return InverseResult(v, pred, e, float(np.sum(em**2)), emax, erms, nit, reachable, msg,
                         time.perf_counter() - t_start)
