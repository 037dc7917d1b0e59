"""Dynamics-aware lag compensation: volts pre-shaped in time so that the moving sample shows
each frame's planned shape at the instant its capture is taken.

The static plan gives each frame ``k`` volts ``V*_k`` whose static shape ``u_k = u(V*_k)`` (the
coupling model's prediction) is what the capture at ``c_k = t_k + 1/fps`` should show. Played as
they are, the sample lags and rings behind them: its shape at ``c_k`` is the static shape plus
the modes' lag (:class:`~metatwin.control.sequences.response.ModalResponse`), which on the 4x4
overshoots a step by a third one frame later. Here each frame's command ``V_k`` (held from
``t_k`` to ``t_{k+1}``) is chosen, frame after frame, with the modes' state carried from the
commands before it, to minimise

    |x(c_k; V_k) - u_k|^2 / L^2 + lookahead |x(c_{k+1}; V_k, V*_{k+1}) - u_{k+1}|^2 / L^2
        + smooth_v_weight |V_k - V_{k-1}|^2

over the feasible set, where ``x(c_k; V)`` is the predicted shape at the capture (the static
shape under ``V`` plus the modes' lag after one period from their state at ``t_k``: linear in
``V``), and the second term the shape one frame later if the next frame played its static
volts (it keeps the modes from being left ringing for the next frame to undo). Both are linear in
``V_k``, so each frame is one bounded least-squares problem of the model-driven inverse
(:func:`metatwin.control.inverse.solve_inverse`) with the predicted response as its model: the
feasible set (the box and the beam-current limit) holds for every command.

A held frame reproduces its static volts (the modes at rest on their static amplitudes): the
compensation only adds the lead the dynamics need. The static shapes enter only through the
model's increments, so a model that is off by a constant (or a closed-mode correction the model
does not know) is carried over unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.control.coupling import LinearModel
from metatwin.control.feasible import FeasibleSet
from metatwin.control.inverse import solve_inverse
from metatwin.control.sequences.response import ModalResponse

__all__ = ["DEFAULT_LOOKAHEAD", "Compensated", "compensate_lag"]

F64 = NDArray[np.float64]

#: the weight of the next frame's predicted error against this frame's
DEFAULT_LOOKAHEAD = 0.5


@dataclass(frozen=True)
class Compensated:
    """The pre-shaped schedule: ``volts`` (T, P) to switch at the frames' times, the predicted
    node heights at each capture ``predicted_mm`` (T, K), and the same for the static volts played
    as they are, ``uncompensated_mm`` (T, K) (mm)."""

    volts: F64
    predicted_mm: F64
    uncompensated_mm: F64


def _modal_drive(model: LinearModel, resp: ModalResponse) -> tuple[F64, F64]:
    """``p(V) = Bm V + b0``: the modes' static amplitudes under the volts, with the static shape
    the model's prediction ``u_s(V) = C V + c0``."""
    c0 = model.u0_mm - model.c_mm_per_v @ model.v0_v
    return resp.from_shape @ model.c_mm_per_v + resp.hidden_per_v, resp.from_shape @ c0


def compensate_lag(static_v: F64, model: LinearModel, resp: ModalResponse, fps: float, feasible: FeasibleSet,
                   length_mm: float, smooth_v_weight: float, lookahead: float = DEFAULT_LOOKAHEAD) -> Compensated:
    """Pre-shape ``static_v`` (T, P) (see the module doc); the sample starts at rest under 0 V."""
    sv = np.asarray(static_v, dtype=float)
    n_frames = sv.shape[0]
    dt = 1e3 / fps
    t11, t12, t21, t22 = resp.transition(dt)
    s = resp.node_shapes_mm
    c = model.c_mm_per_v
    c0 = model.u0_mm - c @ model.v0_v
    bm, b0 = _modal_drive(model, resp)
    coef = t11 * (1.0 - t11) - t12 * t21  # the next capture's lag, per unit of p(V) now
    g1 = c - s @ (t11[:, None] * bm)  # x(c_k; V) = g1 V + h1(state)
    g2 = s @ (coef[:, None] * bm)  # lag at c_{k+1} = g2 V + h2(state)
    w = float(np.sqrt(max(lookahead, 0.0)))
    goal = sv @ c.T + c0  # the static plan's shapes (the model's prediction)
    a, a_dot = resp.rest().a, resp.rest().a_dot
    fa, fa_dot = a.copy(), a_dot.copy()
    prev = sv[0]
    out, pred, plain = [], [], []
    for k in range(n_frames):
        h1 = c0 - s @ (t11 * b0) + s @ (t11 * a + t12 * a_dot)
        rows, base, rhs = [g1], [h1], [goal[k]]
        if w > 0:
            p_next = bm @ sv[min(k + 1, n_frames - 1)] + b0
            h2 = s @ (coef * b0 + t11 * (t11 * a + t12 * a_dot - p_next) + t12 * (t21 * a + t22 * a_dot))
            rows.append(w * g2)
            base.append(w * h2)
            rhs.append(np.zeros(len(h2)))
        # the stacked prediction as a linear model of its own (v0 = 0), aimed at the plan's shapes
        stacked = LinearModel(model.sample_name, np.vstack(rows), np.zeros(model.n_ports), np.concatenate(base),
                              "lag")
        res = solve_inverse(stacked, np.concatenate(rhs), length_mm, feasible, prior_v=prev,
                            reg=smooth_v_weight if smooth_v_weight > 0 else 1e-8)
        v = feasible.project(np.asarray(res.volts, dtype=float))
        pred.append(g1 @ v + h1)
        plain.append(g1 @ sv[k] + c0 - s @ (t11 * b0) + s @ (t11 * fa + t12 * fa_dot))
        a, a_dot = _step(a, a_dot, bm @ v + b0, (t11, t12, t21, t22))
        fa, fa_dot = _step(fa, fa_dot, bm @ sv[k] + b0, (t11, t12, t21, t22))
        out.append(v)
        prev = v
    return Compensated(np.asarray(out), np.asarray(pred), np.asarray(plain))


def _step(a: F64, a_dot: F64, p: F64, t: tuple[F64, F64, F64, F64]) -> tuple[F64, F64]:
    t11, t12, t21, t22 = t
    lag = a - p
    return p + t11 * lag + t12 * a_dot, t21 * lag + t22 * a_dot
