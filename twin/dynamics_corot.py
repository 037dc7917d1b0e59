"""Time response of the corotational model (``sim.model = corot``, the twin's default) to a step.

``M q'' + F_d(q, q') + grad E(q) = 0``, with ``E`` the same geometrically exact total energy
whose stable stationary points the statics solve finds (``metatwin.twin.statics.corot_solver``), so a
damped response comes to rest on an equilibrium of the statics.

- ``M``: every piece's mass lumped onto the translations of its two ends
  (``Pieces.end_mass_mg``, each vertex's split by where it lies along the chord). It is invariant under rotation
  however large. The node rotations carry no inertia of their own: a piece that turns moves its
  two end masses, which carries its inertia about axes across its chord; its twist about the
  chord, whose inertia is that of the 0.16 mm ribbon width (m w^2 / 12, ~1% of m l^2 / 3 for a
  0.7 mm piece), is left out, and the rotations follow the translations through the energy.
  The flat meshes' first modes with it equal those of the fine linear frame mesh with its own
  vertex masses within 0.1% (tests/test_twin_dynamics.py).
- ``F_d``: Rayleigh damping that turns with the pieces (:class:`_Stepper`), set by
  ``metatwin.twin.dynamics.Damping`` as for the superelements.
- Integration: Newmark's rule with a little numerical dissipation (``NEWMARK_GAMMA``); each step
  is solved by Newton's method with the statics' mixed-integration-point tangent (the piece
  stresses extrapolated linearly over the Newton update), and a step that Newton does not
  solve is split in two. With the displacement tangent and one fixed step the steps do not
  converge on this energy, which is far from quadratic beyond ~0.05 mm: hence the mixed
  tangent and the step splitting.

Time in ms, lengths in mm, masses in mg (mg mm / ms^2 = mN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from metatwin.core.errors import DeviceError
from metatwin.twin.dynamics import Damping, Response, rayleigh, rise_time_ms, settle_time_ms
from metatwin.twin.statics import corot_solver
from metatwin.twin.statics.corot_solver import Assembler, CorotModel, element_loads

F64 = NDArray[np.float64]

#: Newton iterations one time step may take
STEP_ITER = 12
#: the most sub-steps one output interval may be split into
MAX_SPLIT = 256
#: Newmark's gamma (beta = (gamma + 1/2)^2 / 4): a little numerical dissipation of what the time
#: step does not resolve (gamma = 1/2 is the average acceleration rule, which leaves the massless
#: rotations' stiff components ringing from step to step and needed 1.8x the Newton iterations on
#: the 4x4's step response); the resolved modes gain a damping ratio of about
#: (gamma - 1/2) w dt / 2, 8e-4 at the 4x4's first mode and dt = 0.25 ms, against zeta = 0.3
NEWMARK_GAMMA = 0.55
NEWMARK_BETA = (NEWMARK_GAMMA + 0.5) ** 2 / 4


def lumped_mass_mg(red: CorotModel) -> F64:
    """The diagonal of the lumped mass matrix (n_dof,): each piece's end masses on its end
    translations (mg); rotations carry none."""
    m = red.pieces.end_mass_mg
    per = np.zeros(red.dof.shape)
    per[:, 0:3], per[:, 6:9] = m[:, :1], m[:, 1:]
    ok = red.dof >= 0
    return np.bincount(red.dof[ok], weights=per[ok], minlength=red.n_dof).astype(np.float64)


def first_frequency_hz(asm: Assembler, k0: sp.csc_matrix, mass: F64) -> float:
    """Lowest natural frequency (Hz) of the tangent ``k0`` (mN/mm) with the lumped mass (mg):
    shift-invert Lanczos on ``K x = w^2 M x`` with the tangent's own LDL' (``M`` is only positive
    semi-definite: the rotations' infinite eigenvalues never show)."""
    lu = asm.factor(k0)
    if lu is None or not lu.positive_definite():
        raise DeviceError("response: the starting state is not a stable equilibrium (indefinite tangent)")
    n = len(mass)
    op = spla.LinearOperator((n, n), matvec=lambda x: lu.solve(np.asarray(x, dtype=np.float64).ravel()),
                             dtype=np.float64)
    w2 = spla.eigsh(k0, k=1, M=sp.diags(mass).tocsc(), sigma=0.0, OPinv=op, which="LM",
                    v0=np.ones(n), return_eigenvectors=False)[0]
    return float(np.sqrt(max(float(w2), 0.0)) / (2 * np.pi) * 1e3)  # rad/ms -> Hz


@dataclass
class _State:
    """The integrator's state: dofs (mm, rad), their velocities and Newmark accelerations, and the
    piece stresses the next mixed tangent starts from."""

    q: F64
    v: F64
    a: F64
    sig: F64


class _Stepper:
    """Newmark steps (``NEWMARK_GAMMA``) of ``M q'' + F_d(q, q') + grad E(q) = 0`` for one set
    of loads, with the damping force ``F_d = alpha M q' + beta sum_e J_e' K_e J_e q'_e``: drag on
    the translations and Kelvin-Voigt damping of every piece's *deformation rate* ``J_e q'_e``
    (``J_e`` its local deformation's Jacobian at the current state, ``K_e`` its stiffness). That
    is Rayleigh damping that turns with the pieces: at small amplitude it is ``alpha M + beta K``,
    as for the superelements, but a rigid rotation of a piece is not damped. (Rayleigh damping
    on the fixed starting tangent ``K0`` would keep damping the legs' twist as in the flat state,
    where it is stiff, after they have tilted, where it is soft: the 4x4's step response would
    creep, 17.6% short of the equilibrium after 150 ms.)

    Newton with the mixed tangent (and ``beta c_d J' K J`` for the damping, ``J`` frozen over
    the update) solves each step; a step whose updates grow, or that has not converged in
    STEP_ITER iterations, fails, and the caller halves it (right after a load step the massless
    rotations jump towards their new balance, which one long step's Newton may not reach)."""

    def __init__(self, asm: Assembler, mass: F64, alpha: float, beta: float, tol_mm: float):
        self.asm, self.mass, self.alpha, self.beta, self.tol = asm, mass, alpha, beta, tol_mm
        self.diag = np.zeros(asm.pattern.nnz)
        self.diag[asm.pattern.diagonal] = mass
        self.iterations = 0

    def step(self, s: _State, h: float) -> _State | None:
        asm, pat = self.asm, self.asm.pattern
        k = asm.data["k"]
        dof, ok = asm.red.dof, asm._ok
        gamma, bet = NEWMARK_GAMMA, NEWMARK_BETA
        c_m, c_d = 1.0 / (bet * h**2), gamma / (bet * h)
        base = s.q + h * s.v + (0.5 - bet) * h**2 * s.a  # x - base = bet h^2 acc
        x = s.q + h * s.v + 0.5 * h**2 * s.a  # constant-acceleration predictor
        sig = s.sig
        steps: list[float] = []
        for _ in range(STEP_ITER):
            acc = c_m * (x - base)
            vel = s.v + h * ((1.0 - gamma) * s.a + gamma * acc)
            grad, hmat, dloc, jac = asm.mixed(x, sig)
            kj = k @ jac  # (H, 12, 12)
            rate = np.einsum("hij,hj->hi", kj, asm.gather(vel))  # K_e J_e q'_e
            f_damp = np.einsum("hji,hj->hi", jac, rate)
            r = self.mass * (acc + self.alpha * vel) + grad + self.beta * np.bincount(
                dof[ok], weights=f_damp[ok], minlength=len(grad))
            d_tan = np.swapaxes(jac, 1, 2) @ kj  # J' K J
            values = (c_m + c_d * self.alpha) * self.diag + hmat.data + c_d * self.beta * pat.values(d_tan[asm._okm])
            lu = asm.factor(pat.csc(values))
            self.iterations += 1
            if lu is None:
                return None
            dx = np.asarray(lu.solve(-r), dtype=np.float64)
            step = float(np.abs(dx).max())
            if not np.isfinite(step) or (steps and step > corot_solver.BLOW * max(steps[0], 1e-2)):
                return None
            sig = corot_solver._linear_stress(k, dloc, jac, asm.gather(dx))
            x = x + dx
            steps.append(step)
            if corot_solver._converged(steps, self.tol):
                acc = c_m * (x - base)
                return _State(x, s.v + h * ((1.0 - gamma) * s.a + gamma * acc), acc, sig)
        return None


def integrate(red: CorotModel, current_to_ma: F64, q0: F64, mass: F64, alpha: float, beta: float, dt_ms: float,
              n_steps: int, tol_mm: float) -> tuple[F64, int, int]:
    """Node heights (n_steps + 1, K) relative to ``q0`` (an equilibrium, at rest) every ``dt_ms``
    after the beam currents step to ``current_to_ma``, with the lumped mass and the damping
    ``alpha`` (1/ms), ``beta`` (ms) of :class:`_Stepper`; also the Newton iterations spent and the most
    sub-steps one interval took (an interval whose step fails is split in two, again and again,
    down to dt / MAX_SPLIT)."""
    asm = Assembler(red, element_loads(red, np.asarray(current_to_ma, dtype=float)))
    stepper = _Stepper(asm, mass, alpha, beta, tol_mm)
    nodes = red.node_dof[:, 2]
    grad0 = asm.gradient(q0)
    a0 = np.where(mass > 0, -grad0 / np.where(mass > 0, mass, 1.0), 0.0)  # the rotations carry no inertia
    state = _State(q0.copy(), np.zeros_like(q0), a0, corot_solver._stress(asm.data, asm.gather(q0)))
    out = np.zeros((n_steps + 1, len(nodes)))
    most = 1
    for n in range(1, n_steps + 1):
        parts = 1
        while True:
            s: _State | None = state
            for _ in range(parts):
                s = stepper.step(s, dt_ms / parts) if s is not None else None
            if s is not None:
                break
            parts *= 2
            if parts > MAX_SPLIT:
                raise DeviceError(f"response: no converged time step at step {n} (t = {n * dt_ms:.2f} ms) "
                                  f"even at dt / {MAX_SPLIT}")
        state, most = s, max(most, parts)
        out[n] = state.q[nodes] - q0[nodes]
    return out, stepper.iterations, most


def damped_step(red: CorotModel, q0: F64, current_from_ma: F64, current_to_ma: F64, damping: Damping,
                dt_ms: float, n_steps: int, tol_mm: float = 1e-7) -> tuple[F64, float]:
    """Node heights (n_steps + 1, K) relative to ``q0`` (the equilibrium under
    ``current_from_ma``, at rest) every ``dt_ms`` after the currents step to ``current_to_ma``,
    with Rayleigh coefficients set by ``damping`` at the first mode of the starting state; and
    that first frequency (Hz, with the lumped mass)."""
    asm0 = Assembler(red, element_loads(red, np.asarray(current_from_ma, dtype=float)))
    _, _, k0 = asm0.terms(q0)
    mass = lumped_mass_mg(red)
    f1 = first_frequency_hz(asm0, k0, mass)
    alpha, beta = rayleigh(damping, 2 * np.pi * f1 * 1e-3)
    out, _, _ = integrate(red, np.asarray(current_to_ma, dtype=float), q0, mass, alpha, beta, dt_ms, n_steps, tol_mm)
    return out, f1


def corot_step_response(red: CorotModel, current_from_ma: F64, current_to_ma: F64, duration_ms: float,
                        dt_ms: float, damping: Damping, tol_mm: float = 1e-7) -> Response:
    """Response of the corotational model to a step of beam currents (mA) from its equilibrium
    under ``current_from_ma`` (settled from flat), every ``dt_ms`` for ``duration_ms``.

    ``final_dz_mm`` is the statics' answer from the same start (the quasi-static path,
    ``solve_static`` warm from the starting state), which the rise and settling times refer to;
    a damped response comes to rest there (tests/test_twin_dynamics.py), except where the sample
    has several stable states under the new volts (README "Load-path dependence": slack 2x2
    drives) and the sudden step ends in another one: then the last samples stay off
    ``final_dz_mm`` and ``settle5_ms`` is inf. The first frequency is the starting state's,
    with the lumped mass."""
    i_from, i_to = np.asarray(current_from_ma, dtype=float), np.asarray(current_to_ma, dtype=float)
    q0 = corot_solver.solve_static(red, i_from, tol_mm=tol_mm).q
    n_steps = round(duration_ms / dt_ms)
    out, f1 = damped_step(red, q0, i_from, i_to, damping, dt_ms, n_steps, tol_mm)
    nodes = red.node_dof[:, 2]
    q_end = corot_solver.solve_static(red, i_to, q0, tol_mm=tol_mm).q
    t = np.arange(n_steps + 1, dtype=np.float64) * dt_ms
    final = q_end[nodes] - q0[nodes]
    j = int(np.argmax(np.abs(final)))
    fj = float(final[j])
    return Response(t, out, final, f1, rise_time_ms(t, out[:, j], fj), settle_time_ms(t, out[:, j], fj))


#: the damped dynamics of a step is at rest once no translation moves faster than this (mm/ms,
#: i.e. 10 um/s: a thousandth of the stereo resolution per frame at 30 fps) ...
REST_MM_PER_MS = 1e-5
#: ... within this much device time (ms); the time step (ms) of that integration
REST_MAX_MS = 2000.0
REST_DT_MS = 0.5


def rest_after_step(red: CorotModel, q0: F64, current_to_ma: F64, damping: Damping = Damping(),  # noqa: B008
                    dt_ms: float = REST_DT_MS, max_ms: float = REST_MAX_MS,
                    tol_mm: float = 1e-7) -> tuple[F64, float, int]:
    """Where the sample comes to rest after its beam currents step to ``current_to_ma`` from the
    state ``q0`` (at rest): the damped dynamics of the step (:class:`_Stepper`, lumped mass,
    Rayleigh damping with the ratio ``damping.zeta`` at the first mode of the unloaded flat
    sample, a stable reference every sample has), integrated every ``dt_ms`` until no translation
    moves faster than REST_MM_PER_MS. Returns the state at rest (not yet polished to an
    equilibrium), the device time it took (ms) and the Newton iterations spent; a
    :class:`DeviceError` when it is still moving after ``max_ms``.

    This is what the device does when its volts jump, and the twin's answer where the
    quasi-static path from ``q0`` cannot be followed (:meth:`metatwin.twin.mechanics.Corotational.settle`)."""
    mass, alpha, beta = flat_damping(red, damping)
    asm = Assembler(red, element_loads(red, np.asarray(current_to_ma, dtype=float)))
    stepper = _Stepper(asm, mass, alpha, beta, tol_mm)
    grad0 = asm.gradient(q0)
    a0 = np.where(mass > 0, -grad0 / np.where(mass > 0, mass, 1.0), 0.0)
    state = _State(np.array(q0, dtype=float), np.zeros(red.n_dof), a0, corot_solver._stress(asm.data, asm.gather(q0)))
    moving = mass > 0
    t = 0.0
    while t < max_ms:
        state, t = _split_step(stepper, state, dt_ms, t), t + dt_ms
        if float(np.abs(state.v[moving]).max()) < REST_MM_PER_MS:
            return state.q, t, stepper.iterations
    raise DeviceError(f"settle: the step's damped dynamics still move after {max_ms:.0f} ms of device time")


def flat_damping(red: CorotModel, damping: Damping = Damping()) -> tuple[F64, float, float]:  # noqa: B008
    """The lumped mass (n_dof,) (mg) and the Rayleigh coefficients ``alpha`` (1/ms), ``beta`` (ms)
    with the ratio ``damping.zeta`` at the first mode of the unloaded flat sample: one damping
    for every state of a sample, as a material's is."""
    zero = np.zeros(len(red.sample.beams))
    asm0 = Assembler(red, element_loads(red, zero))
    _, _, k_flat = asm0.terms(np.zeros(red.n_dof))
    mass = lumped_mass_mg(red)
    alpha, beta = rayleigh(damping, 2 * np.pi * first_frequency_hz(asm0, k_flat, mass) * 1e-3)
    return mass, alpha, beta


def _split_step(stepper: _Stepper, state: _State, dt_ms: float, t_ms: float) -> _State:
    """One interval ``dt_ms`` of ``stepper``, split in two again and again (down to dt / MAX_SPLIT)
    where a step does not converge."""
    parts = 1
    while True:
        s: _State | None = state
        for _ in range(parts):
            s = stepper.step(s, dt_ms / parts) if s is not None else None
        if s is not None:
            return s
        parts *= 2
        if parts > MAX_SPLIT:
            raise DeviceError(f"dynamics: no converged time step at t = {t_ms:.2f} ms even at dt / {MAX_SPLIT}")


#: the default time step (ms) of the twin's motion on a clock (``sim.motion_dt_ms``)
MOTION_DT_MS = 0.5


class Motion:
    """The sample moving on a clock while its beam currents switch (a sequence played in time):
    the corotational Newmark integrator of the time response (:class:`_Stepper`, lumped mass,
    Rayleigh damping of :func:`flat_damping`) whose state (dofs, velocities, accelerations)
    carries across switches. ``q0``: the starting state, at rest."""

    def __init__(self, red: CorotModel, q0: F64, damping: Damping = Damping(),  # noqa: B008
                 dt_ms: float = MOTION_DT_MS, tol_mm: float = 1e-7) -> None:
        self.red, self.dt_ms, self.tol_mm = red, dt_ms, tol_mm
        self.mass, self.alpha, self.beta = flat_damping(red, damping)
        q = np.array(q0, dtype=float)
        asm0 = Assembler(red, element_loads(red, np.zeros(len(red.sample.beams))))
        sig = corot_solver._stress(asm0.data, asm0.gather(q))
        self.state = _State(q, np.zeros(red.n_dof), np.zeros(red.n_dof), sig)
        self.stepper: _Stepper | None = None
        self.t_ms = 0.0

    @property
    def q(self) -> F64:
        """The current dofs (mm, rad)."""
        return self.state.q

    def switch(self, beam_current_ma: F64) -> None:
        """The beam currents (mA) switch now."""
        asm = Assembler(self.red, element_loads(self.red, np.asarray(beam_current_ma, dtype=float)))
        self.stepper = _Stepper(asm, self.mass, self.alpha, self.beta, self.tol_mm)
        s = self.state
        grad = asm.gradient(s.q)
        # the new loads' acceleration, with the drag (the pieces' damping enters from the first step)
        force = -grad - self.mass * self.alpha * s.v
        a = np.where(self.mass > 0, force / np.where(self.mass > 0, self.mass, 1.0), 0.0)
        self.state = _State(s.q, s.v, a, corot_solver._stress(asm.data, asm.gather(s.q)))

    def advance(self, dt_ms: float) -> None:
        """Integrate ``dt_ms`` (ms) of device time under the present currents."""
        if self.stepper is None:
            raise DeviceError("dynamics: advance before any switch of the currents")
        left = float(dt_ms)
        while left > 1e-12:
            h = min(self.dt_ms, left)
            self.state = _split_step(self.stepper, self.state, h, self.t_ms)
            self.t_ms += h
            left -= h
