"""The device's time response, known from the twin: its modes about the 0 V state.

The twin's motion (:class:`metatwin.twin.dynamics_corot.Motion`) is ``M q'' + F_d(q, q') +
grad E(q) = 0`` with the lumped mass ``M`` and Rayleigh damping ``alpha M + beta K`` at small
amplitude (:func:`~metatwin.twin.dynamics_corot.flat_damping`). About the 0 V state (tangent
``K``) its lowest modes ``K phi_i = w_i^2 M phi_i`` each move as a damped oscillator,

    a_i'' + 2 zeta_i w_i a_i' + w_i^2 (a_i - p_i) = 0,   zeta_i = alpha / (2 w_i) + beta w_i / 2,

towards ``p_i``, the mode's share of the static shape the volts hold. The node heights are
``u = S Phi a`` (``S``: the node heights of each mode, (K, n)). The static shape itself comes from
the statics (the nonlinear equilibrium, or the coupling model's prediction of it), not from the
linearised loads: on the 1x8 beams a 0.2 V drive bends the equilibrium twice as far as the 0 V
tangent predicts, while the motion towards it still rings at the tangent's modes. So the modes'
static amplitudes are those that make up the static node shape, ``p = W u_s`` with ``W`` the
pseudo-inverse of ``S Phi`` (``n = K`` modes: one per node, the shape then entirely modal), and

    u(t) = u_s + S Phi (a(t) - W u_s).

Between two switches the static shape holds, and each mode's ``(a_i - p_i, a_i')`` moves by the
exact 2 x 2 transition of its oscillator over the time step (:meth:`ModalResponse.transition`).
The 4x4's first mode is near 20 Hz with ``zeta`` 0.17 there (the twin's damping ratio 0.3 is set
at the flat sample's first mode): a step's shape one 30 fps frame later overshoots its static
shape by about a third (``tests/test_sequence_lag.py`` checks the model against the twin's own
integrator).

:func:`twin_response` builds it from a twin backend (the corotational model): the tangent at the
0 V state, its factorisation and a shift-invert Lanczos for the lowest ``K`` modes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

__all__ = ["TRUST_RATIO", "ModalResponse", "ModalState", "Validation", "fit_response", "scaled", "twin_response"]

F64 = NDArray[np.float64]

#: the modes are trusted when they predict the twin's motion after a step at most this fraction as
#: far off as the static shape does (:func:`fit_response`)
TRUST_RATIO = 0.8
#: modes kept per node: some of the lowest modes barely move the nodes (a beam's sideways or
#: twisting modes), so the node shapes need more modes than nodes to be spanned
MODES_PER_NODE = 2
#: the pseudo-inverse of the modes' node heights drops directions below this fraction of its
#: largest singular value (modes that barely move a node)
RCOND = 1e-3


@dataclass(frozen=True)
class ModalState:
    """The modes' amplitudes ``a`` (n,) and rates ``a_dot`` (n,) (per ms)."""

    a: F64
    a_dot: F64


@dataclass(frozen=True)
class ModalResponse:
    """The modes: ``node_shapes_mm`` (K, n) (``S Phi``: the node heights of each unit modal
    amplitude, mm), ``omega_rad_ms`` (n,), ``zeta`` (n,), ``from_shape`` (n, K) (``W``: the modal
    amplitudes that make up a node shape); ``wall_s`` the time it took to build."""

    node_shapes_mm: F64
    omega_rad_ms: F64
    zeta: F64
    from_shape: F64
    hidden_per_v: F64
    wall_s: float = 0.0

    @property
    def n_modes(self) -> int:
        return int(self.omega_rad_ms.size)

    @property
    def f_hz(self) -> F64:
        """(n,) the modes' natural frequencies (Hz)."""
        return np.asarray(self.omega_rad_ms / (2 * np.pi) * 1e3)

    def rest(self) -> ModalState:
        """At rest under 0 V."""
        return ModalState(np.zeros(self.n_modes), np.zeros(self.n_modes))

    def transition(self, dt_ms: float) -> tuple[F64, F64, F64, F64]:
        """Each mode's free motion of ``(a - p, a_dot)`` over ``dt_ms`` (ms): the entries
        ``(t11, t12, t21, t22)`` (each (n,)) of ``expm([[0, 1], [-w^2, -2 zeta w]] dt)``, from the
        oscillator's two roots ``r = -zeta w +- w sqrt(zeta^2 - 1)`` (a double root by ``expm``)."""
        w, z, t = self.omega_rad_ms, self.zeta, float(dt_ms)
        root = w * np.sqrt(z.astype(complex) ** 2 - 1.0)
        r1, r2 = -z * w + root, -z * w - root
        e1, e2 = np.exp(r1 * t), np.exp(r2 * t)
        split = np.abs(r1 - r2) > 1e-9 * w
        d = np.where(split, r1 - r2, 1.0)
        out = np.real(np.array([(r1 * e2 - r2 * e1) / d, (e1 - e2) / d, r1 * r2 * (e2 - e1) / d,
                                (r1 * e1 - r2 * e2) / d]))
        for i in np.flatnonzero(~split):
            out[:, i] = sla.expm(np.array([[0.0, 1.0], [-w[i] ** 2, -2.0 * z[i] * w[i]]]) * t).ravel()
        return out[0], out[1], out[2], out[3]

    def static_amplitude(self, static_mm: F64, volts: F64) -> F64:
        """(n,) the modes' static amplitudes while the static node shape is ``static_mm`` (K,)
        (mm) under ``volts`` (P,): ``W u_s + N B V``."""
        return np.asarray(self.from_shape @ np.asarray(static_mm, dtype=float)
                          + self.hidden_per_v @ np.asarray(volts, dtype=float))

    def advance(self, state: ModalState, static_mm: F64, volts: F64, dt_ms: float) -> ModalState:
        """The modes after ``dt_ms`` (ms) while the static shape is ``static_mm`` (K,) (mm) under
        ``volts`` (P,)."""
        t11, t12, t21, t22 = self.transition(dt_ms)
        p = self.static_amplitude(static_mm, volts)
        lag = state.a - p
        return ModalState(p + t11 * lag + t12 * state.a_dot, t21 * lag + t22 * state.a_dot)

    def shape_mm(self, state: ModalState, static_mm: F64, volts: F64) -> F64:
        """(K,) the node heights (mm) with the modes at ``state`` while the static shape is
        ``static_mm`` under ``volts``: ``u_s + S Phi (a - p)``."""
        u = np.asarray(static_mm, dtype=float)
        return np.asarray(u + self.node_shapes_mm @ (state.a - self.static_amplitude(u, volts)))


def twin_response(twin: Any, n_modes: int | None = None, about_v: F64 | None = None) -> ModalResponse:
    """The :class:`ModalResponse` of a twin backend (:class:`metatwin.twin.backend.TwinBackend`,
    corotational model) about its 0 V state, with its ``n_modes`` lowest modes (default: as many
    as the sample has nodes; fewer where the model has fewer). The twin is left in its 0 V state
    (``reset``)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from metatwin.twin.dynamics_corot import flat_damping
    from metatwin.twin.statics.corot_solver import Assembler, element_loads

    t0 = time.perf_counter()
    if getattr(getattr(twin, "sim", None), "model", None) != "corot":
        raise ConfigError("the twin's time response needs sim.model = 'corot' (the clocked twin's model)")
    red = twin.reduced
    a_ma = np.asarray(twin.network.current_matrix, dtype=float)[: len(red.sample.beams)]
    twin.reset()
    base = np.zeros(len(red.sample.beams))
    if about_v is not None:
        twin.apply(np.asarray(about_v, dtype=float))
        base = a_ma @ np.asarray(about_v, dtype=float)
    q0 = np.asarray(twin.snapshot().q, dtype=float)
    twin.reset()
    mass, alpha, beta = flat_damping(red)
    asm0 = Assembler(red, element_loads(red, base))
    _, g0, k0 = asm0.terms(q0)
    lu = asm0.factor(k0)
    if lu is None or not lu.positive_definite():
        raise ConfigError("the twin's 0 V state is not a stable equilibrium (indefinite tangent)")
    n = red.n_dof
    nodes = red.node_dof[:, 2]
    wanted = MODES_PER_NODE * len(nodes) if n_modes is None else int(n_modes)
    k = max(1, min(wanted, int(np.count_nonzero(mass > 0)) - 2))
    op = spla.LinearOperator((n, n), matvec=lambda x: lu.solve(np.asarray(x, dtype=np.float64).ravel()),
                             dtype=np.float64)
    w2, phi = spla.eigsh(k0, k=k, M=sp.diags(mass).tocsc(), sigma=0.0, OPinv=op, which="LM", v0=np.ones(n))
    order = np.argsort(w2)
    w2, phi = np.maximum(w2[order], 1e-30), phi[:, order]
    force = np.zeros((n, a_ma.shape[1]))
    for p in range(a_ma.shape[1]):  # the Lorentz loads of 1 V on each port, at the 0 V geometry
        force[:, p] = -(Assembler(red, element_loads(red, base + a_ma[:, p])).gradient(q0) - g0)
    b = (phi.T @ force) / w2[:, None]  # each mode's static amplitude per port volt, linearised
    w = np.sqrt(w2)
    shapes = np.asarray(phi[nodes])
    pinv = np.linalg.pinv(shapes, rcond=RCOND)
    hidden = (np.eye(k) - pinv @ shapes) @ b
    zeta = alpha / (2 * w) + beta * w / 2
    return ModalResponse(shapes, w, zeta, pinv, hidden, time.perf_counter() - t0)


@dataclass(frozen=True)
class Validation:
    """How well the modes predict the twin's own motion after a step between two static states
    (``step_mm``: the largest node move): the largest node error (mm) of the modes' prediction
    (``model_error_mm``) and of the static shape (``static_error_mm``) over the captures one and
    two periods after the switch; ``trusted``: ``model_error_mm <= TRUST_RATIO * static_error_mm``;
    ``omega_scale``/``zeta_scale``: the factors on the modes' frequencies and damping ratios
    fitted to that motion (:func:`fit_response`)."""

    step_mm: float
    model_error_mm: float
    static_error_mm: float
    trusted: bool
    omega_scale: float = 1.0
    zeta_scale: float = 1.0

    def to_dict(self) -> dict[str, float | bool]:
        return {"step_mm": self.step_mm, "model_error_mm": self.model_error_mm,
                "static_error_mm": self.static_error_mm, "trusted": self.trusted,
                "omega_scale": self.omega_scale, "zeta_scale": self.zeta_scale}


def scaled(resp: ModalResponse, omega_scale: float, zeta_scale: float) -> ModalResponse:
    """``resp`` with its frequencies and damping ratios multiplied by these factors."""
    return ModalResponse(resp.node_shapes_mm, resp.omega_rad_ms * omega_scale, resp.zeta * zeta_scale,
                         resp.from_shape, resp.hidden_per_v, resp.wall_s)


def _predicted(resp: ModalResponse, start: F64, final: F64, from_v: F64, to_v: F64, dt_ms: float,
               n: int) -> F64:
    """(n, K) the modes' node heights every ``dt_ms`` after the step, from rest on ``start``."""
    state = ModalState(resp.static_amplitude(start, from_v), np.zeros(resp.n_modes))
    out = []
    for _ in range(n):
        state = resp.advance(state, final, to_v, dt_ms)
        out.append(resp.shape_mm(state, final, to_v))
    return np.asarray(out)


def fit_response(twin: Any, resp: ModalResponse, from_v: F64, to_v: F64, period_ms: float, n_periods: int = 2,
                 samples_per_period: int = 4) -> tuple[ModalResponse, Validation]:
    """Identify the step response from the twin's own motion: step the twin (on its clock) from
    rest under ``from_v`` to ``to_v`` (P,), record its node heights ``samples_per_period`` times a
    period for ``n_periods`` periods, and fit one factor on all the modes' frequencies and one on
    their damping ratios to that motion (least squares over the samples; the twin's integrator
    may damp the upper modes more than their Rayleigh ratio, or its stiffness differ along the
    move). Then compare, at the captures (every period), the fitted modes' prediction with the
    static shape: the modes are trusted where they are at most TRUST_RATIO as far off. A sample
    whose stiffness does not hold over the move (the 1x8 beams pass a snap-through region near
    their 0 V sag) may fail it. The twin is left in its 0 V state."""
    import scipy.optimize as so

    twin.reset()
    twin.apply(np.asarray(from_v, dtype=float))
    start = np.asarray(twin.static_dz_mm(), dtype=float)
    twin.apply_timed(np.asarray(to_v, dtype=float))
    final = np.asarray(twin.static_dz_mm(), dtype=float)
    dt = period_ms / samples_per_period
    n = n_periods * samples_per_period
    seen = []
    for _ in range(n):
        twin.advance(dt)
        seen.append(np.asarray(twin.node_dz_mm(), dtype=float))
    twin.reset()
    x = np.asarray(seen)

    def loss(logs: F64) -> float:
        r = scaled(resp, float(np.exp(logs[0])), float(np.exp(logs[1])))
        return float(np.sum((_predicted(r, start, final, from_v, to_v, dt, n) - x) ** 2))

    best = so.minimize(loss, np.zeros(2), method="Nelder-Mead",
                       options={"xatol": 1e-3, "fatol": 1e-12, "maxiter": 200})
    logs = np.clip(best.x if best.fun < loss(np.zeros(2)) else np.zeros(2), np.log(0.25), np.log(4.0))
    fitted = scaled(resp, float(np.exp(logs[0])), float(np.exp(logs[1])))
    captures = np.arange(samples_per_period - 1, n, samples_per_period)
    pred = _predicted(fitted, start, final, from_v, to_v, dt, n)[captures]
    model_err = float(np.abs(x[captures] - pred).max())
    static_err = float(np.abs(x[captures] - final).max())
    return fitted, Validation(float(np.abs(final - start).max()), model_err, static_err,
                              model_err <= TRUST_RATIO * static_err, float(np.exp(logs[0])), float(np.exp(logs[1])))
