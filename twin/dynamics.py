"""Time response of the twin to a voltage step: the fast models' equations of motion.

For the corotational model (the twin's default) see ``metatwin.twin.dynamics_corot``, which this module's
:func:`step_response` calls; what follows is the superelement model's.

``M q'' + D q' + grad E(q) = 0`` on the condensed model: ``M`` the condensed (Guyan) mass of the
rods (mg), ``E`` the same total potential energy whose minimum is the static equilibrium (so the
response ends exactly on :func:`metatwin.twin.statics.solver.solve_static`'s answer), ``D`` Rayleigh
damping ``alpha M + beta K0`` (``K0`` the tangent at the starting state) with the damping ratio
``zeta`` at the first mode and at ``hi_ratio`` times its frequency (lighter in between, heavier
above, so the stiff higher modes die out).

Damping (documented assumption, not a measurement): a 7.5 um polyimide ribbon in air is damped by
viscous drag, squeeze film and PI's loss; the paper reports a settled response within 0.07 s and
no ringing to speak of. The default ``zeta = 0.3`` is an assumption that gives a 90% rise well
inside that on the 4x4 (see ``metatwin response``); change it with ``--zeta``.

Integration: Newmark's average acceleration (trapezoidal, unconditionally stable, no numerical
damping), each step solved by Newton on the nonlinear elastic force; time in ms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.twin.statics import solver
from metatwin.twin.statics.solver import Reduced

if TYPE_CHECKING:
    from metatwin.twin.statics.corot_solver import CorotModel

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Damping:
    """Rayleigh damping set by the damping ratio ``zeta`` at the first mode and at ``hi_ratio`` x
    its frequency."""

    zeta: float = 0.3
    hi_ratio: float = 10.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.zeta < 5.0):
            raise ConfigError(f"damping zeta must be in [0, 5), got {self.zeta!r}")
        if not self.hi_ratio > 1.0:
            raise ConfigError(f"damping hi_ratio must be > 1, got {self.hi_ratio!r}")


@dataclass(frozen=True)
class Response:
    """Node displacements ``node_dz_mm`` (T, K) at times ``t_ms`` (T,), relative to the start,
    the final static equilibrium ``final_dz_mm`` (K,), the first natural frequency (Hz), and the
    90% rise time and 5% settling time (ms) of the node that moves most."""

    t_ms: F64
    node_dz_mm: F64
    final_dz_mm: F64
    f1_hz: float
    rise90_ms: float
    settle5_ms: float


def rayleigh(damping: Damping, w1_rad_ms: float) -> tuple[float, float]:
    """Rayleigh coefficients ``alpha`` (1/ms) and ``beta`` (ms) that give the damping ratio
    ``zeta(w) = alpha / (2 w) + beta w / 2`` equal to ``damping.zeta`` at the first mode ``w1``
    (rad/ms) and at ``hi_ratio`` times it."""
    w1, w2 = w1_rad_ms, damping.hi_ratio * w1_rad_ms
    return 2 * damping.zeta * w1 * w2 / (w1 + w2), 2 * damping.zeta / (w1 + w2)


def first_frequency_hz(red: Reduced, k0: sp.spmatrix) -> float:
    """Lowest natural frequency (Hz) of the tangent ``k0`` (mN/mm) with the condensed mass (mg)."""
    w2 = la.eigh(k0.toarray(), red.mass.toarray(), eigvals_only=True, subset_by_index=[0, 0])[0]
    return float(np.sqrt(max(w2, 0.0)) / (2 * np.pi) * 1e3)  # rad/ms -> Hz


def check_times(duration_ms: float, dt_ms: float) -> None:
    """Refuse a response that is not ``0 < dt_ms <= duration_ms`` (ms) (:class:`ConfigError`)."""
    if not (duration_ms > 0 and dt_ms > 0 and dt_ms <= duration_ms):
        raise ConfigError(f"response: need 0 < dt_ms <= duration_ms, got dt {dt_ms}, duration {duration_ms}")


def step_response(
    red: Reduced | CorotModel,
    current_from_ma: F64,
    current_to_ma: F64,
    duration_ms: float = 150.0,
    dt_ms: float = 0.25,
    damping: Damping = Damping(),
    tol_mm: float = 1e-7,
) -> Response:
    """Response to a step of beam currents (mA) from the equilibrium under ``current_from_ma``,
    on either fast model."""
    check_times(duration_ms, dt_ms)
    if not isinstance(red, Reduced):  # the twin's default, geometrically exact model
        from metatwin.twin.dynamics_corot import corot_step_response

        return corot_step_response(red, current_from_ma, current_to_ma, duration_ms, dt_ms, damping, tol_mm)
    solve_static, Assembler, element_loads = solver.solve_static, solver.Assembler, solver.element_loads
    q0 = solve_static(red, current_from_ma, tol_mm=tol_mm).q
    q_end = solve_static(red, current_to_ma, q0, tol_mm=tol_mm).q
    asm0 = Assembler(red, element_loads(red, np.asarray(current_from_ma, dtype=float)))
    _, _, k0 = asm0.terms(q0)
    m = red.mass.tocsc()
    w1 = 2 * np.pi * first_frequency_hz(red, k0) * 1e-3  # rad/ms
    alpha, beta = rayleigh(damping, w1)
    d = (alpha * m + beta * k0).tocsc()
    asm = Assembler(red, element_loads(red, np.asarray(current_to_ma, dtype=float)))
    n_steps = round(duration_ms / dt_ms)
    q, v = q0.copy(), np.zeros_like(q0)
    _, g, _ = asm.terms(q)
    a = spla.spsolve(m, -g) if np.any(g) else np.zeros_like(q)
    nodes = red.node_dof[:, 2]
    out = np.zeros((n_steps + 1, len(nodes)))
    c_m, c_d = 4.0 / dt_ms**2, 2.0 / dt_ms
    for n in range(1, n_steps + 1):
        q_pred = q + dt_ms * v + 0.25 * dt_ms**2 * a  # initial guess
        x = q_pred.copy()
        for _ in range(30):
            acc = c_m * (x - q - dt_ms * v) - a
            vel = v + 0.5 * dt_ms * (a + acc)
            _, g, h = asm.terms(x)
            r = m @ acc + d @ vel + g
            jac = (c_m * m + c_d * d + h).tocsc()
            dx = spla.spsolve(jac, -r)
            x = x + dx
            if float(np.abs(dx).max()) < tol_mm:
                break
        else:
            raise DeviceError(f"response: Newton did not converge at step {n} (t = {n * dt_ms:.2f} ms)")
        acc = c_m * (x - q - dt_ms * v) - a
        v = v + 0.5 * dt_ms * (a + acc)
        q, a = x, acc
        out[n] = q[nodes] - q0[nodes]
    t = np.arange(n_steps + 1, dtype=np.float64) * dt_ms
    final = q_end[nodes] - q0[nodes]
    j = int(np.argmax(np.abs(final)))
    fj = float(final[j])
    return Response(t, out, final, w1 / (2 * np.pi) * 1e3, rise_time_ms(t, out[:, j], fj),
                    settle_time_ms(t, out[:, j], fj))


def rise_time_ms(t_ms: F64, x: F64, final: float, level: float = 0.9) -> float:
    """First time ``x`` reaches ``level`` of ``final`` (ms); inf if it never does."""
    if final == 0:
        return 0.0
    hit = np.flatnonzero((x / final) >= level)
    return float(t_ms[hit[0]]) if hit.size else float("inf")


def settle_time_ms(t_ms: F64, x: F64, final: float, band: float = 0.05) -> float:
    """Time after which ``x`` stays within ``band`` (fraction of ``final``) of it (ms); inf if not."""
    if final == 0:
        return 0.0
    inside = np.abs(x - final) <= band * abs(final)
    if not inside[-1]:
        return float("inf")
    out = np.flatnonzero(~inside)
    return float(t_ms[out[-1] + 1]) if out.size else 0.0
