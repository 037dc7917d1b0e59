"""The corotational piece model (``sim.model = corot``): assembly and nonlinear static solve.

Kinematics: every beam segment is a chain of short condensed pieces (``twin.statics.pieces``)
whose energy is geometrically exact in rotation (``twin.statics.corot``): a piece may rotate and
tilt without limit, only the strain inside it is linear. That lets the serpentine's legs twist out
of plane under load, the mechanism that makes a real serpentine much softer at large deflection
than any small-rotation model. Loads are potentials (gravity; Lorentz forces that follow the wire),
so the equilibrium is a stationary point of one total energy, found by Newton's method with the
exact Hessian (shifted towards positive definite where it is not): it does not depend on a time
step. On one beam a flat start and a warm start along a load path agree within 0.01%; on the 2x2
mesh different load paths can settle up to 1.7% apart (nearby equilibria of the legs'
out-of-plane states; README).

Node crossings: rows and columns are continuous through a node; at the crossing they share the
position (``pin``, as the MuJoCo reference ties them with connect constraints) or position and
rotation (``rigid``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from control.errors import ConfigError, DeviceError
from twin.actuation.field import FieldSpec
from twin.samples import Sample
from twin.statics import corot
from twin.statics.pieces import PIECE_MM, Pieces, build_pieces
from twin.statics.solver import Assembler as SuperelementAssembler
from twin.statics.solver import (
    DofNumbering,
    StaticResult,
    TangentCache,
    _newton_direction,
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
    num = DofNumbering(sample, node_joint)
    new, point_dofs, node_t = num.new, num.point_dofs, num.node_t
    dofs: list[list[int]] = []
    for bi, seg in enumerate(sample.beams):
        mine = [k for k, pc in enumerate(pcs.pieces) if pc.beam == bi]
        m = len(mine)
        ends = [point_dofs(seg.start, seg.axis)]
        ends += [new(6) for _ in range(1, m)]
        ends.append(point_dofs(seg.end, seg.axis))
        split = new(6) if seg.name in cut else None  # the cut opens the middle junction
        for j in range(m):
            a, b = ends[j], ends[j + 1]
            if split is not None and j == m // 2:
                a = split
            dofs.append(a + b)
    dof = np.array(dofs, dtype=np.int64)
    n_dof = num.count
    return CorotModel(sample, pcs, dof, n_dof, np.array([node_t[n] for n in sample.node_names]), pcs.beam_of)


def element_loads(red: CorotModel, beam_current_ma: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """The pieces' energy data under the given beam currents (mA, ``sample.beams`` order)."""
    return red.pieces.data(np.asarray(beam_current_ma, dtype=float))


class Assembler(SuperelementAssembler):
    """Total potential energy (mN mm), gradient and sparse Hessian of the whole model for fixed
    beam currents (``data`` from :func:`element_loads`); dof gathering as for the superelements."""

    def __init__(self, red: CorotModel, data: dict[str, NDArray[np.float64]]):
        super().__init__(red, data)  # type: ignore[arg-type]
        self.data = data

    def energy(self, qg: NDArray[np.float64]) -> float:
        return float(corot.energies(self.gather(qg), self.data).sum())

    def gradient(self, qg: NDArray[np.float64]) -> NDArray[np.float64]:
        grad_e = corot.gradients(self.gather(qg), self.data)
        return np.bincount(self.red.dof[self._ok], weights=grad_e[self._ok], minlength=self.red.n_dof).astype(
            np.float64)

    def terms(self, qg: NDArray[np.float64], exact: bool = True) -> tuple[float, NDArray[np.float64], sp.csc_matrix]:
        """Energy, gradient (n_dof,) and exact Hessian (n_dof, n_dof) at ``qg`` (``exact`` is kept
        for callers of the former model; the Hessian is always exact)."""
        qe = self.gather(qg)
        energy_e, grad_e, hess_e = corot.terms(qe, self.data)
        n = self.red.n_dof
        grad = np.bincount(self.red.dof[self._ok], weights=grad_e[self._ok], minlength=n).astype(np.float64)
        hmat = sp.csc_matrix((hess_e[self._okm], self._rc), shape=(n, n))
        return float(energy_e.sum()), grad, hmat


def _shifted_direction(hmat: sp.csc_matrix, grad: NDArray[np.float64], cache: TangentCache | None) -> NDArray[
        np.float64]:
    scale = float(np.abs(hmat.diagonal()).max())
    eye = sp.identity(hmat.shape[0], format="csc")
    for k in range(-8, 3):
        try:
            lu = spla.splu((hmat + eye * (scale * 10.0**k)).tocsc())
        except RuntimeError:
            continue
        dq = np.asarray(lu.solve(-grad), dtype=np.float64)
        if np.all(np.isfinite(dq)) and float(grad @ dq) < 0:
            if cache is not None:
                cache.lu = lu
            return dq
    raise DeviceError("static solve: no descent direction (Hessian singular at every shift)")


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


def _plain_newton(asm: Assembler, q: NDArray[np.float64], nodes: NDArray[np.int64], tol_mm: float,
                  max_iter: int, cache: TangentCache | None) -> tuple[NDArray[np.float64], int, float, float] | None:
    """Full Newton steps from a nearby equilibrium; None as soon as one exceeds the first."""
    steps: list[float] = []
    for it in range(1, max_iter + 1):
        _, grad, hmat = asm.terms(q)
        dq = _newton_direction(hmat, grad, cache)
        if not np.all(np.isfinite(dq)):
            return None
        step = float(np.abs(dq[nodes]).max()) if nodes.size else 0.0
        if steps and step > steps[0]:  # not contracting (the later steps may wobble, never grow)
            return None
        q = q + dq
        steps.append(step)
        if _converged(steps, tol_mm):
            return q, it, step, float(np.abs(grad).max())
    return None


def solve_static(
    red: CorotModel,
    beam_current_ma: NDArray[np.float64],
    q0: NDArray[np.float64] | None = None,
    *,
    tol_mm: float = 1e-7,
    max_iter: int = 400,
    cache: TangentCache | None = None,
) -> StaticResult:
    """Equilibrium under the given beam currents (mA, ``sample.beams`` order).

    Stops when the largest Newton update of any node translation is below ``tol_mm`` (default
    0.1 nm), or below ``max(10 tol_mm, STALL_MM)`` (0.1 um) for four updates that no longer shrink
    (the round-off floor, or a nearly singular Hessian next to a neighbouring equilibrium), or below
    ``STALL_LOOSE_MM`` (1 um) for ten updates that made no progress; ``step_mm`` of the result says
    which.

    From a warm start ``q0`` (an equilibrium under nearby currents) the solve first takes full
    Newton steps, which converge in a few iterations; an energy line search would reject them,
    since a straight step that turns the stiff ribbon's pieces stretches them to second order. When
    the full steps stop contracting, or from flat, it runs Newton with an Armijo line search on the
    total energy, which converges from any start. ``cache`` keeps the last factorised Hessian
    between calls: the next solve's Newton steps are then conjugate gradients preconditioned by it
    (a few triangular solves instead of a factorisation), with a fresh factorisation whenever that
    does not converge.
    """
    data = element_loads(red, np.asarray(beam_current_ma, dtype=float))
    asm = Assembler(red, data)
    nodes = red.node_dof.ravel()
    n_plain = 0
    if q0 is not None:
        plain = _plain_newton(asm, np.array(q0, dtype=float), nodes, tol_mm, 12, cache)
        if plain is not None:
            return StaticResult(*plain)
        n_plain = 12
    q = np.zeros(red.n_dof) if q0 is None else np.array(q0, dtype=float)
    step = np.inf
    steps: list[float] = []
    for it in range(1, max_iter + 1):
        e0, grad, hmat = asm.terms(q)
        res = float(np.abs(grad).max())
        dq = _newton_direction(hmat, grad, cache)
        if not (np.all(np.isfinite(dq)) and float(grad @ dq) < 0):
            # singular or indefinite Hessian (a compressed or buckling piece): shift it towards
            # positive definite until the step is a descent direction
            dq = _shifted_direction(hmat, grad, cache)
        alpha = 1.0
        slope = float(grad @ dq)
        step = float(np.abs(dq[nodes]).max()) if nodes.size else 0.0  # the full Newton step, not alpha dq
        # line search only where the energy can resolve the step (its round-off floor is ~1e-14
        # mN mm); close to the answer, full steps
        searched = float(np.abs(dq).max()) > 1e-4 and -slope > 1e-11
        for _ in range(40 if searched else 0):
            if asm.energy(q + alpha * dq) <= e0 + 1e-4 * alpha * slope + 1e-15 * abs(e0):
                break
            alpha *= 0.5
        if searched and alpha < 1e-3 and step < 1e-2:
            # stalled next to the answer (the step turns stiff pieces): full Newton steps from here
            plain = _plain_newton(asm, q, nodes, tol_mm, 12, cache)
            if plain is not None:
                return StaticResult(plain[0], n_plain + it + plain[1], plain[2], plain[3])
        q = q + alpha * dq
        steps.append(step)
        if _converged(steps, tol_mm):
            return StaticResult(q, n_plain + it, step, res)
    raise DeviceError(
        f"static solve did not converge in {max_iter} Newton iterations (last step {step:.3g} mm)"
    )
