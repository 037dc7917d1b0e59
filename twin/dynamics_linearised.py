"""The twin's motion on a clock, fast: the quasi-static path plus the dynamics linearised about it
(``sim.motion = "linearised"``, the default).

The motion is written ``q(t) = q_s + d(t)``: ``q_s`` the static equilibrium under the present beam
currents (the *anchor*: the twin's settle along the quasi-static path, which every switch makes
anyway), ``d`` the deviation from it. At a switch the anchor moves to the new equilibrium and the
deviation takes up the difference, so that the translations and their velocities are continuous;
between switches the deviation obeys the dynamics of :class:`metatwin.twin.dynamics_corot.Motion`
(the nonlinear Newmark integrator, the reference) linearised at the anchor,

    ``M d'' + C d' + K d = 0``,   ``C = alpha M + beta J' K_e J``,

with ``K`` the corotational tangent at the anchor (the one the settle ended with), ``M`` the
lumped mass and ``C`` the same Rayleigh damping that turns with the pieces
(:func:`metatwin.twin.dynamics_corot.flat_damping`; ``J' K_e J`` at the anchor). No modes are cut:
every dof moves.

The deviation is integrated by TR-BDF2 (Bank, Coughran, Fichtner, Grosse, Rose and Smith 1985,
with ``gamma = 2 - sqrt 2``: a trapezoidal stage and a BDF2 stage that share one matrix,
``c^2 M + c C + K``, ``c = 2 / (gamma h)``, factorised once a switch): second order and L-stable,
so the stiff, overdamped components (the massless rotations' relaxation, the light pieces' axial
modes) die out instead of ringing as they do under the trapezoidal rule; each step is two
back-substitutions, at ``dt_ms`` (4.2 ms: eight steps a 30 fps frame) instead of the nonlinear
integrator's 0.5 ms with Newton iterations and a tangent assembly each.

At a switch the deviation keeps the translations' part; its rotations are the ones that balance
it in the linear model (they carry no inertia: ``d_r = -K_rr^-1 K_rt d_t``), and so are the
rotations' velocities. (The rotations' own difference between two anchors, where a leg has
twisted, would be charged by the linear model as a large spurious strain.)

The linearisation's error is second order in the deviation, but it is not small where the
quasi-static path met a limit point and the settle snapped through (or relaxed) to the new
equilibrium: the anchor lies beyond a soft, strongly nonlinear region the deviation has to cross.
After such a switch (``nonlinear``), and where the anchor's tangent is not positive definite (a
neutral state the settle accepts, about which the linear model would grow without bound), the
time until the next switch is the nonlinear Newmark integrator's (:class:`_Stepper`, 0.5 ms
steps) from where the sample is; the next switch goes on linearised. On a window of the 4x4 morph
whose last frame snaps through, the linear model alone missed the converged motion there by 5.8%
of the largest displacement, and by 5.2% when it took over 10 ms after the switch; the nonlinear
frame by 0.45%, at the Newmark integrator's cost for that frame. ``metatwin bench sequence`` and
``tests/test_twin_motion.py`` measure the motion against the nonlinear integrator at a converged
time step. Time in ms, lengths in mm, masses in mg.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from metatwin.core.errors import DeviceError
from metatwin.twin.dynamics import Damping
from metatwin.twin.dynamics_corot import MOTION_DT_MS, _split_step, _State, _Stepper, flat_damping
from metatwin.twin.statics import corot_solver
from metatwin.twin.statics.corot_solver import Assembler, CorotModel, element_loads
from metatwin.twin.statics.ldl import LDL, Factors, Pattern
from metatwin.twin.statics.solver import TangentCache

__all__ = ["LINEAR_DT_MS", "LinearisedMotion"]

F64 = NDArray[np.float64]

#: the default time step (ms) of the linearised motion (``sim.linear_dt_ms``): eight steps a
#: 30 fps frame
LINEAR_DT_MS = 4.2
#: TR-BDF2's parameter: its two stages share one matrix
GAMMA = 2.0 - np.sqrt(2.0)
#: the nonlinear integrator's Newton tolerance after a snap-through (mm), as the twin's settle
NONLINEAR_TOL_MM = 1e-7


class _RotationBlock:
    """The rotation-rotation block ``K_rr`` of tangents on one pattern, cut out without a sparse
    conversion, and its factorisation: ``slave(x)`` replaces the rotations of ``x`` by those that
    balance its translations, ``-K_rr^-1 K_rt x_t``."""

    def __init__(self, pattern: Pattern, rotation: NDArray[np.bool_]) -> None:
        n = pattern.n
        rows = pattern.indices.astype(np.int64)
        cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(pattern.indptr))
        self.rotation = rotation
        sub = np.cumsum(rotation) - 1  # rotation dof -> its index in the block
        keep = rotation[rows] & rotation[cols]
        self.take = np.flatnonzero(keep)  # positions of the block's entries in the CSC data (column order)
        m = int(rotation.sum())
        self.pattern = Pattern(sub[rows[keep]], sub[cols[keep]], m)
        self.factors = Factors(self.pattern)
        self.lu: LDL | None = None

    def factor(self, k: sp.csc_matrix) -> bool:
        self.lu = self.factors.factor(self.pattern.csc(k.data[self.take]))
        return self.lu is not None and self.lu.positive_definite()

    def slave(self, k: sp.csc_matrix, x: F64) -> F64:
        assert self.lu is not None
        out = np.array(x, dtype=float)
        out[self.rotation] = 0.0
        out[self.rotation] = -self.lu.solve((k @ out)[self.rotation])
        return out


class LinearisedMotion:
    """The sample moving on a clock while its beam currents switch (see the module doc): the
    same interface as :class:`metatwin.twin.dynamics_corot.Motion`, but :meth:`switch` takes the
    equilibrium under the new currents too. ``q0``: the starting state, an equilibrium at rest;
    ``dt_ms``: the largest step of the linear integrator (ms)."""

    def __init__(self, red: CorotModel, q0: F64, damping: Damping = Damping(),  # noqa: B008
                 dt_ms: float = LINEAR_DT_MS) -> None:
        if not dt_ms > 0:
            raise DeviceError(f"dynamics: the linearised motion's step must be > 0 ms, got {dt_ms!r}")
        self.red, self.dt_ms = red, float(dt_ms)
        self.mass, self.alpha, self.beta = flat_damping(red, damping)
        self.anchor = np.array(q0, dtype=float)
        self._d = np.zeros(red.n_dof)  # the deviation from the anchor (mm, rad) ...
        self._v = np.zeros(red.n_dof)  # ... and its rate (mm/ms, rad/ms)
        self.t_ms = 0.0
        self._asm: Assembler | None = None
        self._k: sp.csc_matrix | None = None  # the tangent at the anchor ...
        self._c: sp.csc_matrix | None = None  # ... and the damping there
        self._rot: _RotationBlock | None = None
        self._step: tuple[float, LDL] | None = None  # (h, factorisation of c^2 M + c C + K)
        #: the tangents assembled here (where a settle's cache did not hold the anchor's), and the
        #: switches followed by the nonlinear integrator
        self.tangents = 0
        self.nonlinear_switches = 0
        self._nonlinear: tuple[_Stepper, _State] | None = None  # (the Newmark integrator until the next switch)

    @property
    def q(self) -> F64:
        """The current dofs (mm, rad)."""
        return self.anchor + self._d

    @property
    def v(self) -> F64:
        """The current velocities (mm/ms, rad/ms)."""
        return self._v

    # ----- the anchor -----------------------------------------------------------------------
    def switch(self, beam_current_ma: F64, q_static: F64, cache: TangentCache | None = None,
               nonlinear: bool = False) -> None:
        """The beam currents (mA) switch now, and ``q_static`` is the equilibrium under them
        (the twin's settle along the quasi-static path): it becomes the anchor, the deviation
        takes up the difference. ``cache``: the settle's tangent; where it belongs to
        ``q_static`` (its ``tangent``, ``jac`` and LDL') no assembly is needed.

        The time until the next switch is the nonlinear Newmark integrator's instead where
        ``nonlinear`` (the caller's settle did not follow the path continuously: a snap-through,
        about whose end the linear model holds worst) or where the anchor's tangent is not
        positive definite (a neutral state the settle accepted, about which the linear model
        would grow without bound)."""
        q, v = self.q, self._v
        found = np.array(q_static, dtype=float)
        asm = Assembler(self.red, element_loads(self.red, np.asarray(beam_current_ma, dtype=float)))
        self._asm = asm
        if (cache is not None and cache.q is not None and cache.lu is not None and "tangent" in cache.extra
                and cache.q.shape == found.shape and np.array_equal(cache.q, found)):
            hmat, jac, lu = asm.pattern.csc(cache.extra["tangent"]), cache.extra["jac"], cache.lu
        else:
            _, hmat, _, jac = asm.mixed(found, corot_solver._stress(asm.data, asm.gather(found)))
            self.tangents += 1
            lu = asm.factor(hmat)
        self.anchor = found
        self._nonlinear = None
        if not nonlinear and lu is not None and lu.positive_definite():
            self._use(asm, hmat, jac)
            assert self._k is not None and self._rot is not None
            self._d = self._rot.slave(self._k, q - found)
            self._v = self._rot.slave(self._k, v)
            return
        # the Newmark integrator's state: where the sample is, the new loads' acceleration
        self.nonlinear_switches += 1
        stepper = _Stepper(asm, self.mass, self.alpha, self.beta, NONLINEAR_TOL_MM)
        force = -asm.gradient(q) - self.mass * self.alpha * v
        a = np.where(self.mass > 0, force / np.where(self.mass > 0, self.mass, 1.0), 0.0)
        self._nonlinear = (stepper, _State(q.copy(), v.copy(), a, corot_solver._stress(asm.data, asm.gather(q))))
        self._d, self._v = q - found, v

    def _use(self, asm: Assembler, hmat: sp.csc_matrix, jac: F64) -> None:
        """Linearise about the (positive definite) tangent ``hmat``, with the pieces' deformation
        Jacobians ``jac``: the damping ``alpha M + beta J' K_e J`` on its pattern, the rotation
        block's factorisation, and no step matrix yet."""
        pat = asm.pattern
        d_tan = np.swapaxes(jac, 1, 2) @ (asm.data["k"] @ jac)
        c = self.beta * pat.values(d_tan[asm._okm])
        c[pat.diagonal] += self.alpha * self.mass
        self._k, self._c = hmat, pat.csc(c)
        if self._rot is None:
            self._rot = _RotationBlock(pat, ~(self.mass > 0))
        if not self._rot.factor(hmat):  # (a principal block of a positive definite matrix)
            raise DeviceError("dynamics: the anchor's rotation block is not positive definite")
        self._step = None

    # ----- the deviation --------------------------------------------------------------------
    def _step_lu(self, h: float) -> LDL:
        if self._step is None or self._step[0] != h:
            assert self._asm is not None and self._k is not None and self._c is not None
            pat = self._asm.pattern
            c = 2.0 / (GAMMA * h)
            data = self._k.data + c * self._c.data
            data[pat.diagonal] += c * c * self.mass
            lu = self._asm.factor(pat.csc(data))
            if lu is None:
                raise DeviceError("dynamics: singular step matrix of the linearised motion")
            self._step = (h, lu)
        return self._step[1]

    def advance(self, dt_ms: float) -> None:
        """Integrate ``dt_ms`` (ms) of device time under the present currents, in equal steps of
        at most ``dt_ms`` of the motion."""
        if self._asm is None:
            raise DeviceError("dynamics: advance before any switch of the currents")
        if not dt_ms > 0:
            return
        if self._nonlinear is not None:
            self._advance_nonlinear(float(dt_ms))
            return
        n = max(1, int(np.ceil(dt_ms / self.dt_ms - 1e-9)))
        h = float(dt_ms) / n
        lu = self._step_lu(h)
        m, k, c_mat = self.mass, self._k, self._c
        assert c_mat is not None
        c = 2.0 / (GAMMA * h)
        w = 1.0 / (GAMMA * (2.0 - GAMMA))
        u = (1.0 - GAMMA) ** 2 * w
        d, v = self._d, self._v
        for _ in range(n):
            # trapezoidal stage to t + gamma h ...
            dl = lu.solve(2.0 * c * m * v - 2.0 * (k @ d))
            dg, vg = d + dl, c * dl - v
            # ... and BDF2 through t, t + gamma h, t + h
            dh, vh = w * dg - u * d, w * vg - u * v
            d_new = lu.solve(c * c * m * dh + c * m * vh + c * (c_mat @ dh))
            d, v = d_new, c * (d_new - dh)
        self._d, self._v = d, v
        self.t_ms += float(dt_ms)

    def _advance_nonlinear(self, dt_ms: float) -> None:
        """``dt_ms`` (ms) of the nonlinear Newmark integrator (:class:`~metatwin.twin.dynamics_corot.Motion`'s
        steps of MOTION_DT_MS, each split where Newton does not converge); the deviation follows
        its state."""
        assert self._nonlinear is not None
        stepper, state = self._nonlinear
        left = dt_ms
        while left > 1e-12:
            h = min(MOTION_DT_MS, left)
            state = _split_step(stepper, state, h, self.t_ms)
            self.t_ms += h
            left -= h
        self._nonlinear = (stepper, state)
        self._d, self._v = state.q - self.anchor, state.v
