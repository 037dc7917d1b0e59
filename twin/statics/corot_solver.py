"""The corotational piece model (``sim.model = corot``): assembly and nonlinear static solve.

Kinematics: every beam segment is a chain of short condensed pieces (``metatwin.twin.statics.pieces``)
whose energy is geometrically exact in rotation (``metatwin.twin.statics.corot``): a piece may rotate and
tilt without limit, only the strain inside it is linear. That lets the serpentine's legs twist out
of plane under load, the mechanism that makes a real serpentine much softer at large deflection
than any small-rotation model. Loads are potentials (gravity; Lorentz forces that follow the wire),
so the equilibrium is a stable stationary point of one total energy, followed along the load path
by Newton's method with a mixed-integration-point tangent (``solve_static``): it does not depend on
a time step. On one beam a flat start and a warm start agree within 1e-6; on the 2x2 mesh
different load paths can settle about 1% apart where every segment is taut, and up to ~25% apart
where segments are slack (neighbouring stable states of the wide legs' out-of-plane twist; the
fine MuJoCo rods have several states there too, README "Load-path dependence").

Node crossings: rows and columns are continuous through a node; at the crossing they share the
position (``pin``, as the MuJoCo reference ties them with connect constraints) or position and
rotation (``rigid``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics import corot
from metatwin.twin.statics.ldl import LDL, Factors, Pattern
from metatwin.twin.statics.pieces import PIECE_MM, Pieces, build_pieces
from metatwin.twin.statics.solver import Assembler as SuperelementAssembler
from metatwin.twin.statics.solver import (
    DofNumbering,
    StaticResult,
    TangentCache,
    point_mass_indices,
)


@dataclass(frozen=True)
class CorotModel:
    """The assembled piece model of one (possibly perturbed) sample under one field."""

    sample: Sample
    pieces: Pieces
    dof: NDArray[np.int64]  # (H, 12) global dof per piece dof, -1 = clamped
    n_dof: int
    node_dof: NDArray[np.int64]  # (K, 3) translation dofs of the nodes
    beam_of: NDArray[np.int64] = field(repr=False)  # (H,)
    #: the tangents' sparsity pattern and the pool of their factorisations, made on first use
    tangent: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)


def build_corot(
    sample: Sample,
    field_spec: FieldSpec,
    *,
    cut: tuple[str, ...] = (),
    point_masses: tuple[tuple[str, float, float], ...] = (),
    node_joint: str = "pin",
    ds_mm: float = 0.05,
    piece_mm: float = PIECE_MM,
    gravity: bool = True,
) -> CorotModel:
    """Condense and assemble. ``point_masses``: (beam name, arc fraction, mass mg)."""
    if not (piece_mm > 0 and np.isfinite(piece_mm)):
        raise ConfigError(f"sim.piece_mm must be a positive number of mm, got {piece_mm!r}")
    pm = point_mass_indices(sample, point_masses)
    pcs = build_pieces(sample, field_spec, ds_mm, piece_mm, tuple(pm), gravity)
    num = DofNumbering(sample, node_joint, cut)
    dofs: list[list[int]] = []
    for bi, seg in enumerate(sample.beams):
        dofs += num.chain(seg, sum(1 for pc in pcs.pieces if pc.beam == bi), seg.name in cut)
    dof = np.array(dofs, dtype=np.int64)
    n_dof = num.count
    return CorotModel(sample, pcs, dof, n_dof, np.array([num.node_t[n] for n in sample.node_names]), pcs.beam_of)


def element_loads(red: CorotModel, beam_current_ma: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """The pieces' energy data under the given beam currents (mA, ``sample.beams`` order)."""
    return red.pieces.data(np.asarray(beam_current_ma, dtype=float))


class Assembler(SuperelementAssembler):
    """Total potential energy (mN mm), gradient and sparse Hessian of the whole model for fixed
    beam currents (``data`` from :func:`element_loads`); dof gathering as for the superelements."""

    def __init__(self, red: CorotModel, data: dict[str, NDArray[np.float64]]):
        super().__init__(red, data)  # type: ignore[arg-type]
        self.data = data
        if not red.tangent:
            red.tangent["pattern"] = Pattern(self._rc[0], self._rc[1], red.n_dof)
            red.tangent["factors"] = Factors(red.tangent["pattern"])
        self.pattern: Pattern = red.tangent["pattern"]
        self.factors: Factors = red.tangent["factors"]

    def factor(self, hmat: sp.csc_matrix) -> LDL | None:
        """The LDL' factorisation of a tangent of this model (None where a pivot is zero)."""
        return self.factors.factor(hmat)

    def energy(self, qg: NDArray[np.float64]) -> float:
        return float(corot.energies(self.gather(qg), self.data).sum())

    def gradient(self, qg: NDArray[np.float64]) -> NDArray[np.float64]:
        grad_e = corot.gradients(self.gather(qg), self.data)
        return np.bincount(self.red.dof[self._ok], weights=grad_e[self._ok], minlength=self.red.n_dof).astype(
            np.float64)

    def terms(self, qg: NDArray[np.float64], exact: bool = True) -> tuple[float, NDArray[np.float64], sp.csc_matrix]:
        """Energy, gradient (n_dof,) and exact Hessian (n_dof, n_dof) at ``qg`` (``exact`` matches
        the superelement assembler's signature; the Hessian is always exact)."""
        qe = self.gather(qg)
        energy_e, grad_e, hess_e = corot.terms(qe, self.data)
        n = self.red.n_dof
        grad = np.bincount(self.red.dof[self._ok], weights=grad_e[self._ok], minlength=n).astype(np.float64)
        return float(energy_e.sum()), grad, self.pattern.matrix(hess_e[self._okm])

    def mixed(self, qg: NDArray[np.float64], sig: NDArray[np.float64]) -> tuple[
            NDArray[np.float64], sp.csc_matrix, NDArray[np.float64], NDArray[np.float64]]:
        """Gradient (n_dof,), mixed tangent for the piece stresses ``sig`` (H, 12), and the pieces'
        local deformations (H, 12) and their Jacobians (H, 12, 12) at ``qg``."""
        _, grad_e, hess_e, d, jac = corot.mixed_terms(self.gather(qg), sig, self.data)
        n = self.red.n_dof
        grad = np.bincount(self.red.dof[self._ok], weights=grad_e[self._ok], minlength=n).astype(np.float64)
        return grad, self.pattern.matrix(hess_e[self._okm]), d, jac


def _linear_stress(k: NDArray[np.float64], d: NDArray[np.float64], jac: NDArray[np.float64],
                   dqe: NDArray[np.float64]) -> NDArray[np.float64]:
    """The pieces' stresses (H, 12) extrapolated linearly over a step: ``K (d + J dqe)`` for their
    deformations ``d``, its Jacobians ``J`` and the step of their end dofs ``dqe`` (H, 12) (the
    mixed-integration-point update)."""
    return np.einsum("hij,hj->hi", k, d + np.einsum("hij,hj->hi", jac, dqe))


#: a Newton update (mm) below which a solve that stops shrinking its updates counts as settled:
#: 0.1 um, a tenth of the stereo measurement's resolution (the energy's round-off floor, or a
#: nearly singular Hessian next to a neighbouring equilibrium, can stall Newton just above tol_mm)
STALL_MM = 1e-4


#: a Newton update (mm) that ten iterations have not halved counts as settled too: 1 um, the
#: stereo measurement's resolution (a rare stall next to a neighbouring equilibrium)
STALL_LOOSE_MM = 1e-3


def _converged(steps: list[float], tol_mm: float) -> bool:
    """Newton update below ``tol_mm``; or below ``max(10 tol_mm, STALL_MM)`` for the last four
    updates and no longer shrinking; or below ``STALL_LOOSE_MM`` for ten updates that did not halve
    the ten before."""
    floor = max(10 * tol_mm, STALL_MM)
    if steps[-1] < tol_mm or (len(steps) > 4 and max(steps[-4:]) < floor and steps[-1] >= min(steps[-4:-1])):
        return True
    return len(steps) >= 20 and max(steps[-10:]) < STALL_LOOSE_MM and min(steps[-10:]) > 0.5 * min(steps[-20:-10])


#: load-path steps: a Newton corrector that has not converged in this many iterations, or whose
#: update grows past BLOW times its first (at least 10 um), fails and the step is shortened
CORRECTOR_ITER = 8
BLOW = 10.0
#: intermediate points of the load path are solved to 0.1 um, the last one to ``tol_mm``
PATH_TOL_MM = 1e-4
#: the shortest load-path step before the path counts as stalled (a limit point: snap-through)
MIN_STEP = 1.0 / 128
#: Newton iterations one snap-through may take (on the 4x4 a long snap-through through a flat,
#: curved valley has taken 313)
JUMP_ITER = 600
#: the snap-through descent's first shift of the mixed tangent (mN mm per mm^2 or rad^2), its
#: floor, and its shrink factor after an accepted step; the smallest pivots of a settled 4x4
#: tangent are ~2e-3
LM_MU0 = 1e-2
LM_MU_MIN = 1e-9
LM_SHRINK = 3.0


def _stress(data: dict[str, NDArray[np.float64]], qe: NDArray[np.float64]) -> NDArray[np.float64]:
    """The pieces' stresses ``K d`` (H, 12) at end dofs ``qe``."""
    _, d = corot.frames(qe, data["chord"])
    return np.einsum("hij,hj->hi", data["k"], d)


@dataclass
class _Point:
    """A solved point of the load path: state, piece stresses, the last tangent (its LU and the
    deformation Jacobians it was built with) and the Newton counts."""

    q: NDArray[np.float64]
    sig: NDArray[np.float64]
    lu: LDL | None
    jac: NDArray[np.float64] | None
    iterations: int
    step: float
    residual: float
    hmat: sp.csc_matrix | None = None


def _quadratic_done(steps: list[float], tol_mm: float) -> bool:
    """Whether the update after the last one would be below ``tol_mm``, at the rate of the last
    two (``s3 ~ s2^2 / s1``: conservative, the mixed tangent converges faster than linearly but
    not quite quadratically), where they clearly converge (the last below a tenth of the one
    before): it saves the confirming iteration."""
    if len(steps) < 2 or not 0.0 < steps[-1] < 0.1 * steps[-2]:
        return False
    return steps[-1] ** 2 / steps[-2] < tol_mm


def _corrector(asm: Assembler, r0: NDArray[np.float64], lam: float, start: _Point, nodes: NDArray[np.int64],
               tol_mm: float) -> tuple[_Point | None, int]:
    """Newton with the mixed tangent on ``g(q) - (1 - lam) r0 = 0``; (None, iterations) when it
    fails (a singular tangent, a growing update, or no convergence in CORRECTOR_ITER)."""
    q, sig = start.q, start.sig
    k = asm.data["k"]
    steps: list[float] = []
    for it in range(1, CORRECTOR_ITER + 1):
        grad, hmat, d, jac = asm.mixed(q, sig)
        grad = grad - (1.0 - lam) * r0
        lu = asm.factor(hmat)
        if lu is None:
            return None, it
        dq = np.asarray(lu.solve(-grad), dtype=np.float64)
        step = float(np.abs(dq[nodes]).max()) if nodes.size else float(np.abs(dq).max())
        if not np.isfinite(step) or (steps and step > BLOW * max(steps[0], 1e-2)):
            return None, it
        # the stresses follow the linearised deformation, not the deformation of the new state
        sig = _linear_stress(k, d, jac, asm.gather(dq))
        q = q + dq
        steps.append(step)
        if _converged(steps, tol_mm) or (tol_mm < PATH_TOL_MM and _quadratic_done(steps, tol_mm)):
            return _Point(q, sig, lu, jac, it, step, float(np.abs(grad).max()), hmat), it
    return None, CORRECTOR_ITER


def _follow(asm: Assembler, q0: NDArray[np.float64], nodes: NDArray[np.int64], tol_mm: float, max_iter: int,
            first_step: float, known: _Point | None = None) -> tuple[_Point, int, bool]:
    """Follow the equilibrium from ``q0`` to the loads of ``asm`` along the Newton homotopy
    ``g(q) - (1 - lam) g(q0) = 0``, lam from 0 to 1 (``q0`` solves it at lam = 0: from an
    equilibrium under other loads it is the quasi-static path as those loads change into these;
    from flat, all loads grow together).

    Each step predicts along the path's tangent (one solve with the last LU) and corrects with
    mixed-tangent Newton; steps double after a quick corrector and shrink after a failed one.
    Where the steps shrink below MIN_STEP the path has a limit point and the equilibrium snaps
    through: the solve then minimises the total energy under the final loads from the last state
    of the path (``_jump``), as the device would jump to a stable state and settle there.
    ``known``: the last tangent at ``q0`` from the solve that ended there, which makes the first
    predictor a chord step instead of a bare start.
    Every solved point is checked for stability (``_escape``); from an unstable one (the path
    went through a bifurcation) the solve goes downhill to a stable state (``_jump``) and on.
    Returns the end point, the Newton iterations spent and whether it snapped through.
    """
    r0 = asm.gradient(q0)
    point = _Point(q0, _stress(asm.data, asm.gather(q0)), None, None, 0, np.inf, float(np.abs(r0).max()))
    if known is not None:
        point.lu, point.jac, point.sig = known.lu, known.jac, known.sig
    lam, dl, total, flips = 0.0, first_step, 0, 0
    k = asm.data["k"]
    while total < max_iter:
        l1 = min(1.0, lam + dl)
        tol = tol_mm if l1 == 1.0 else max(tol_mm, PATH_TOL_MM)
        start = point
        if point.lu is not None and point.jac is not None:  # tangent predictor
            dq = -(l1 - lam) * np.asarray(point.lu.solve(r0), dtype=np.float64)
            if np.all(np.isfinite(dq)):
                sig = point.sig + np.einsum("hij,hj->hi", k, np.einsum("hij,hj->hi", point.jac, asm.gather(dq)))
                start = _Point(point.q + dq, sig, None, None, 0, np.inf, np.inf)
        new, used = _corrector(asm, r0, l1, start, nodes, tol)
        total += used
        if new is None and dl * 0.5 < MIN_STEP:  # a limit point: snap through and settle
            end, used = _jump(asm, r0, 1.0, point.q, nodes, tol_mm, JUMP_ITER)
            return end, total + used, True
        if new is None:
            dl *= 0.5
            continue
        if (flips < MAX_FLIPS or l1 == 1.0) and new.hmat is not None and (
                off := _escape(asm, r0, l1, new.q, new.hmat, new.lu)) is not None:
            # the path has gone through a bifurcation onto an unstable branch: leave it downhill
            new, used = _jump(asm, r0, l1, off[0], nodes, tol, JUMP_ITER, _shift_past(off[1]))
            total, flips, dl = total + used, flips + 1, 0.5 * dl
        lam, point = l1, new
        if lam == 1.0:
            return point, total, False
        dl = min(1.0, 2.0 * dl) if used <= 3 else (0.7 * dl if used >= 6 else dl)
    raise DeviceError(f"static solve: no equilibrium reached in {total} Newton iterations (load path at {lam:.4f})")


#: unstable branches one path may leave on its way (its end is always made stable)
MAX_FLIPS = 8


def _unstable_direction(hmat: sp.csc_matrix, lu: LDL | None = None) -> tuple[NDArray[np.float64], float] | None:
    """A direction of negative curvature of the tangent ``hmat`` and its curvature ``v'Hv / v'v``
    (``lu`` the tangent's LDL' factorisation, if known), or None when it is positive definite (a
    stable equilibrium; the negative pivots of the LDL' count the negative eigenvalues, Sylvester's
    law of inertia). The direction is x = P' (I + L)^-T e_j for the most negative pivot d_j
    (x' H x = d_j), sharpened to an eigenvector of a negative eigenvalue by shift-invert Lanczos
    started from x, shifted to twice x's curvature (the most negative eigenvalue lies below x's
    curvature; a shift far below it, as the pivot d_j often is, made Lanczos take hundreds of
    solves), or x itself where that fails."""
    lu = lu if lu is not None else Factors().factor(hmat)
    if lu is None:
        return None
    found = lu.pivot_direction()
    if found is None:
        return None
    v = found[0]
    if not np.all(np.isfinite(v)):
        return None
    v = v / np.linalg.norm(v)
    curv = float(v @ (hmat @ v))
    if curv >= 0:
        return None
    try:  # ARPACK's default start is random: answers must repeat
        w, vec = spla.eigsh(hmat, k=1, sigma=2.0 * curv, which="LM", tol=1e-6, maxiter=300, v0=v)
        if w[0] < 0:
            return np.asarray(vec[:, 0], dtype=np.float64), float(w[0])
    except (spla.ArpackError, RuntimeError):
        pass
    return v, curv


#: an unstable state from which the way downhill gains less than this (mN mm = 1e-15 J) counts as
#: neutral, i.e. settled: such saddles are nearly flat modes, and a descent would circle them for
#: ever (seen on the 2x2 scenario: gains of 1e-14 to 1e-10 mN mm, again and again)
NEUTRAL_MN_MM = 1e-9


#: the escape from a saddle moves its largest dof by 1e-5 (mm or rad), doubling this many times at
#: most (to ~1e-2, where the mixed energy along a straight line still follows its quadratic model)
ESCAPE_DOUBLINGS = 10


def _escape(asm: Assembler, r0: NDArray[np.float64], lam: float, q: NDArray[np.float64], hmat: sp.csc_matrix,
            lu: LDL | None) -> tuple[NDArray[np.float64], float] | None:
    """The state downhill of an unstable equilibrium ``q`` of the homotopy at ``lam`` (``hmat``
    its tangent, ``lu`` the tangent's LDL' if known) and the negative curvature it left along, or
    None when it is stable or neutral.

    Downhill is along the straight line ``q + a v`` from the negative-curvature direction ``v``
    (``_unstable_direction``), judged by the mixed energy (``_mixed_energy``: a straight move turns
    stiff ribbon pieces and stretches them to second order, which the true energy charges at the
    same order as the gain along ``v``, and which the descent that follows takes out again); the
    largest dof moves from 1e-5 (mm or rad) and doubles while the mixed energy falls and the
    linearisation holds (MISS_RATIO), at most ESCAPE_DOUBLINGS times. A gain below NEUTRAL_MN_MM
    counts as neutral."""
    found = _unstable_direction(hmat, lu)
    if found is None:
        return None
    down, curv = found
    energy = _homotopy_energy(asm, r0, lam)
    chord = asm.data["chord"]

    def deformation(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return corot.frames(asm.gather(x), chord)[1]

    v = down / max(float(np.abs(down).max()), 1e-300)  # often a local mode of one leg: no node moves
    d0, h = deformation(q), 1e-6
    jv = (deformation(q + h * v) - deformation(q - h * v)) / (2.0 * h)  # the deformations' rate along v
    e0 = energy(q)
    best, m_best = q, e0
    for sign in (1.0, -1.0):
        for a in 1e-5 * 2.0 ** np.arange(ESCAPE_DOUBLINGS + 1):
            trial = q + sign * a * v
            m = _mixed_energy(asm, energy(trial), trial, d0, sign * a * jv)
            if not m < m_best:
                break
            best, m_best = trial, m
    return (best, curv) if m_best < e0 - NEUTRAL_MN_MM else None


def _homotopy_energy(asm: Assembler, r0: NDArray[np.float64], lam: float) -> Any:
    return lambda x: asm.energy(x) - (1.0 - lam) * float(r0 @ x)


def _mixed_energy(asm: Assembler, e_trial: float, trial: NDArray[np.float64], d: NDArray[np.float64],
                  lin: NDArray[np.float64]) -> float:
    """The Hellinger-Reissner (mixed) energy (mN mm) of the state ``trial``, reached from
    deformations ``d`` (H, 12) by a step whose linearised deformation change is ``lin`` (H, 12)
    (``J dq``), with the pieces' stresses extrapolated linearly over it, ``sig = K (d + lin)``:
    ``sum sig . d_trial - 1/2 sig K^-1 sig + loads = E(trial) - 1/2 sum a' K a`` with ``a`` the
    part of the pieces' new deformation that the linearisation missed (``e_trial`` = ``E(trial)``);
    +inf where ``a`` is not small against ``lin`` (above MISS_RATIO of it), where the
    linearisation, and with it the mixed energy, no longer describes the step.
    A straight step that turns a stiff ribbon piece stretches it to second order; in ``E`` that
    stretch costs ``1/2 a' K a``, and an energy test on ``E`` limited a descent along a soft,
    curved valley to steps of a few mrad (hundreds of iterations on the 4x4); the mixed energy,
    the descent's counterpart of the mixed tangent, does not charge it, and the next step takes
    the stretch out again."""
    _, d_new = corot.frames(asm.gather(trial), asm.data["chord"])
    miss = d_new - d - lin
    if not float(np.abs(miss).max()) <= MISS_RATIO * float(np.abs(lin).max()):
        return np.inf
    return e_trial - 0.5 * float(np.einsum("hi,hij,hj->", miss, asm.data["k"], miss))


#: the largest part of a step's deformation change that its linearisation may miss for the mixed
#: energy to judge the step (without the bound a step of several rad can pass on it and send a
#: 4x4 descent far uphill in the true energy before it comes back)
MISS_RATIO = 0.1


def _shift_past(curvature: float) -> float:
    """The first Levenberg-Marquardt shift after leaving a saddle of negative ``curvature``: just
    past it, so that the first steps follow the unstable mode at its own scale (a large shift
    damps a soft mode's steps below the tolerance, and the descent would stop next to the saddle
    and leave it again, a micrometre at a time)."""
    return max(2.0 * abs(curvature), LM_MU_MIN)


def _jump(asm: Assembler, r0: NDArray[np.float64], lam: float, q: NDArray[np.float64], nodes: NDArray[np.int64],
          tol_mm: float, max_iter: int, mu0: float = LM_MU0) -> tuple[_Point, int]:
    """A stable equilibrium of ``g(q) - (1 - lam) r0 = 0`` near ``q`` (a snap-through's end, or
    the way off an unstable branch): a descent on its energy ``E(q) - (1 - lam) r0 . q`` by
    Levenberg-Marquardt steps on the mixed tangent, ``dq = -(H_mix + mu I)^-1 g``.

    The mixed tangent (piece stresses extrapolated linearly from the last step, as in the
    corrector) keeps the stiff ribbon pieces that a step turns from passing for stretched, which
    made a descent on the exact tangent crawl for hundreds of iterations in curved valleys; the
    shift ``mu`` (first ``mu0``) makes every step a descent: it grows (x4) until ``H_mix + mu I``
    is positive definite (the inertia of its LDL') and the step passes an Armijo test on the mixed
    energy (``_mixed_energy``: the true energy less the second-order stretch that the straight
    step gave the pieces it turned), and shrinks (/3) after every accepted step, so that the steps
    become the corrector's Newton steps near a minimum. Where the steps have settled (``_converged`` on every dof), the
    unshifted tangent decides: positive definite, the state is a minimum when its Newton step is
    settled too, or gains less than NEUTRAL_MN_MM (a flat valley), else the shift hid a soft
    mode and the descent goes on with the smallest shift; indefinite, the state is a saddle, left
    downhill (``_escape``), and the descent goes on from just past its curvature
    (``_shift_past``). The end point keeps its tangent's LDL' (a chord predictor for what follows)."""
    q = np.array(q, dtype=float)
    sig = _stress(asm.data, asm.gather(q))
    k = asm.data["k"]
    energy = _homotopy_energy(asm, r0, lam)
    e = energy(q)
    mu, step, used = mu0, np.inf, 0
    steps: list[float] = []
    while used < max_iter:
        grad, hmat, d, jac = asm.mixed(q, sig)
        grad = grad - (1.0 - lam) * r0
        used += 1
        if steps and _converged(steps, tol_mm):
            lu0 = asm.factor(hmat)
            if lu0 is not None and lu0.positive_definite():
                dqn = np.asarray(lu0.solve(-grad), dtype=np.float64)
                newton = float(np.abs(dqn).max())
                if newton < max(10.0 * steps[-1], 10.0 * tol_mm, STALL_MM) or -0.5 * float(grad @ dqn) < NEUTRAL_MN_MM:
                    return _Point(q, sig, lu0, jac, used, step, float(np.abs(grad).max()), hmat), used
                steps, mu = [], LM_MU_MIN  # the shift damped a soft mode: on, with Newton's steps
            else:
                off = _escape(asm, r0, lam, q, hmat, lu0)
                if off is None:  # neutral
                    return _Point(q, sig, None, None, used, step, float(np.abs(grad).max())), used
                q, steps, mu = off[0], [], _shift_past(off[1])  # a saddle: off it, and on
                sig, e = _stress(asm.data, asm.gather(q)), energy(q)
                continue
        for _ in range(60):
            lu = asm.factor(asm.pattern.shifted(hmat, mu))
            if lu is not None and lu.positive_definite():
                dq = np.asarray(lu.solve(-grad), dtype=np.float64)
                slope = float(grad @ dq)
                if np.all(np.isfinite(dq)):
                    trial = q + dq
                    e_trial = energy(trial)
                    # (a step whose predicted gain is below the energy's round-off passes as it is)
                    lin = np.einsum("hij,hj->hi", jac, asm.gather(dq))
                    if _mixed_energy(asm, e_trial, trial, d, lin) <= e + 1e-4 * slope or (
                            -slope <= 1e-13 * max(abs(e), 1.0)):
                        break
            mu *= 4.0
        else:
            raise DeviceError(f"static solve: no descent step at load path {lam:.4f} (shift {mu:.3g})")
        sig = _linear_stress(k, d, jac, asm.gather(dq))
        q, e = trial, e_trial
        step = float(np.abs(dq).max())  # every dof (mm or rad): a descent can leave the nodes settled first
        steps.append(step)
        mu = max(mu / LM_SHRINK, LM_MU_MIN)
    raise DeviceError(f"static solve: no stable state found in {max_iter} Newton iterations of the energy "
                      f"search at load path {lam:.4f} (last step {step:.3g} mm)")


#: the first load-path step from flat (from a warm start the whole change is tried at once)
FLAT_FIRST_STEP = 0.25


def _cached(end: _Point) -> dict[str, NDArray[np.float64]]:
    """What a :class:`TangentCache` keeps of a solve's end point besides its LDL': the piece
    stresses and deformation Jacobians the next predictor needs, and the tangent's CSC data on
    the model's pattern (``tangent``: the clocked motion linearises about it,
    :mod:`metatwin.twin.dynamics_linearised`)."""
    extra = {"sig": end.sig, "jac": end.jac}
    if end.hmat is not None:
        extra["tangent"] = end.hmat.data
    return extra  # type: ignore[return-value]


def solve_static(
    red: CorotModel,
    beam_current_ma: NDArray[np.float64],
    q0: NDArray[np.float64] | None = None,
    *,
    tol_mm: float = 1e-7,
    max_iter: int = 400,
    cache: TangentCache | None = None,
) -> StaticResult:
    """Equilibrium under the given beam currents (mA, ``sample.beams`` order), reached quasi-statically.

    From ``q0`` (an equilibrium under other currents) the solve follows the equilibrium as the
    loads change into the given ones, trying the whole change in one step first; from flat
    (``q0`` None) all loads, gravity included, grow together from zero, FLAT_FIRST_STEP of them
    first (``_follow``). So the answer is a defined one where the legs' out-of-plane states have
    several equilibria: the state reached when the loads change slowly along that path, with a
    snap-through to the neighbouring stable state where the path has a limit point, and always a
    stable (or neutral) one: where the path goes through a bifurcation onto an unstable branch
    the solve leaves it downhill (the inertia of every solved point's LDL'). Each step is
    corrected by Newton's method with the mixed tangent (piece stresses extrapolated linearly,
    ``metatwin.twin.statics.corot._piece_terms``), which converges in a few iterations where the
    displacement tangent needs dozens with a line search.

    Stops when the largest Newton update of any node translation is below ``tol_mm`` (default
    0.1 nm), or when the rate of the last two puts the next below it (``_quadratic_done``), or
    below ``max(10 tol_mm, STALL_MM)`` (0.1 um) for four updates that no longer shrink
    (the round-off floor), or below ``STALL_LOOSE_MM`` (1 um) for ten updates that made no
    progress; ``step_mm`` of the result says which. ``iterations`` counts every Newton iteration
    of the path. ``cache`` keeps the last tangent of a solve: when the next one starts from that
    solve's answer, its first predictor is a chord step with it (saving a tangent).
    """
    asm = Assembler(red, element_loads(red, np.asarray(beam_current_ma, dtype=float)))
    start, first = (np.zeros(red.n_dof), FLAT_FIRST_STEP) if q0 is None else (np.array(q0, dtype=float), 1.0)
    known = None
    if cache is not None and cache.lu is not None and cache.q is not None and q0 is not None and (
            cache.q.shape == start.shape and np.array_equal(cache.q, start)):
        known = _Point(start, cache.extra["sig"], cache.lu, cache.extra["jac"], 0, np.inf, np.inf)
    end, used, snapped = _follow(asm, start, red.node_dof.ravel(), tol_mm, max_iter, first, known)
    if cache is not None and end.jac is not None:
        cache.lu, cache.q, cache.extra = end.lu, end.q.copy(), _cached(end)
    return StaticResult(end.q, used, end.step, end.residual, "snap" if snapped else "path")


#: Newton iterations the overdamped relaxation of a step may take
RELAX_ITER = 3000


def relax_step(red: CorotModel, beam_current_ma: NDArray[np.float64], q0: NDArray[np.float64], *,
               tol_mm: float = 1e-7, cache: TangentCache | None = None) -> StaticResult:
    """The stable state a step of the loads to ``beam_current_ma`` relaxes to from ``q0``, in the
    overdamped limit: a descent on the total energy under the new loads from ``q0`` (``_jump``:
    Levenberg-Marquardt steps on the mixed tangent, every step downhill, its end a minimum), up
    to RELAX_ITER Newton iterations. ``settled_by = "descent"``; a :class:`DeviceError` where it
    stalls."""
    asm = Assembler(red, element_loads(red, np.asarray(beam_current_ma, dtype=float)))
    q = np.array(q0, dtype=float)
    end, used = _jump(asm, asm.gradient(q), 1.0, q, red.node_dof.ravel(), tol_mm, RELAX_ITER)
    if cache is not None and end.jac is not None:
        cache.lu, cache.q, cache.extra = end.lu, end.q.copy(), _cached(end)
    return StaticResult(end.q, used, end.step, end.residual, "descent")
