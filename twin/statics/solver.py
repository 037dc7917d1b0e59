"""Assembly of the condensed network and its nonlinear static solve (Newton with line search).

Kinematics: each half-segment's linear condensed stiffness acts on its end displacements and
rotations, except that the chord stretch is exact: the axial part of the relative end
displacement is replaced by ``|chord + du| - |chord|``. That is the geometric nonlinearity that
stiffens a loaded beam whose ends are held (membrane tension), with small-rotation (von Karman
order) bending. Loads are the Lorentz forces on the fine serpentine in its reference position,
linear in the beam currents, plus gravity. The equilibrium is the unique stationary point of the
total potential energy near the start, found by Newton's method with an exact tangent: it does not
depend on a time step or on the starting state (from flat or warm).

Node crossings: rows and columns are continuous through a node; at the crossing they share the
position (``pin``, as the MuJoCo reference ties them with connect constraints) or position and
rotation (``rigid``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.samples import Beam, Sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics.chord import ChordLaw, phi
from metatwin.twin.statics.superelement import Half, build_halves


@dataclass(frozen=True)
class Reduced:
    """The assembled condensed model of one (possibly perturbed) sample under one field."""

    sample: Sample
    halves: tuple[Half, ...]
    dof: NDArray[np.int64]  # (H, 12) global dof per element dof, -1 = clamped
    n_dof: int
    node_dof: NDArray[np.int64]  # (K, 3) translation dofs of the nodes
    k: NDArray[np.float64] = field(repr=False)  # (H, 12, 12)
    chord: NDArray[np.float64] = field(repr=False)  # (H, 3)
    load_ma: NDArray[np.float64] = field(repr=False)  # (H, 12)
    load_c: NDArray[np.float64] = field(repr=False)  # (H, 12)
    beam_of: NDArray[np.int64] = field(repr=False)  # (H,)
    mass: sp.csr_matrix = field(repr=False)
    chord_law: ChordLaw = field(default_factory=ChordLaw)


def point_mass_indices(sample: Sample, point_masses: tuple[tuple[str, float, float], ...]) -> list[
        tuple[int, float, float]]:
    """(beam name, arc fraction, mass mg) -> (beam index, fraction, mass), names checked."""
    names = [b.name for b in sample.beams]
    out = []
    for beam, frac, mass in point_masses:
        if beam not in names:
            raise ConfigError(f"mass: no beam named '{beam}' in sample {sample.name}")
        out.append((names.index(beam), float(frac), float(mass)))
    return out


def floating_runs(sample: Sample, cut: tuple[str, ...]) -> set[tuple[str, str]]:
    """The (node, axis) pairs whose line (a row or a column: port, nodes, port) the ``cut`` beams
    have parted from both its ports: runs of nodes joined by intact beams that reach no port
    through an intact beam. Refuses (:class:`ConfigError`) cuts that leave a node with no intact
    beam at all: that piece of the sample falls away."""
    lines: dict[str, list[Beam]] = {}
    for beam in sample.beams:
        lines.setdefault(beam.name.split(".")[0], []).append(beam)
    floating: set[tuple[str, str]] = set()
    for line in lines.values():
        line.sort(key=lambda bm: int(bm.name.split(".")[1]))
        nodes = [bm.end for bm in line[:-1]]
        run: list[str] = []
        anchored = line[0].name not in cut
        for j, node in enumerate(nodes):
            run.append(node)
            if line[j + 1].name in cut or j == len(nodes) - 1:
                if j == len(nodes) - 1 and line[-1].name not in cut:
                    anchored = True
                if not anchored:
                    floating.update((n, line[0].axis) for n in run)
                run, anchored = [], False
    for node in sample.node_names:
        if all(bm.name in cut for bm in sample.beams if node in (bm.start, bm.end)):
            raise ConfigError(f"perturbation.cut: every beam at node {node} is cut, so that piece of the sample "
                              "falls away; cut fewer beams there")
    return floating


class DofNumbering:
    """Global dof numbers: 3 translations per node, rotations per node and axis ('pin') or shared
    ('rigid', and at every node of a sample with node patches, which bond the crossing:
    :mod:`metatwin.twin.statics.patches`); ports are clamped (-1). ``new(n)`` hands out the next n
    numbers.

    With ``cut`` beams, a line (row or column) parted from both its ports (:func:`floating_runs`)
    hangs from its crossings only, where pins would let it spin about its own axis or swing
    about a node: there the line's rotation is the crossing's own (the other axis's), as the
    bonded ribbons of a real crossing carry it."""

    def __init__(self, sample: Sample, node_joint: str, cut: tuple[str, ...] = ()):
        if node_joint not in ("pin", "rigid"):
            raise ConfigError(f"sim.node_joint must be 'pin' or 'rigid', got {node_joint!r}")
        self.count = 0
        self.node_t = {name: self.new(3) for name in sample.node_names}
        self.node_r: dict[tuple[str, str], list[int]] = {}
        floating = floating_runs(sample, cut) if cut else set()
        for name in sample.node_names:
            if sample.sample.column_beams and ((name, "row") in floating or (name, "col") in floating):
                shared = self.new(3)
                self.node_r[(name, "row")] = self.node_r[(name, "col")] = shared
            elif node_joint == "rigid" or sample.sample.patch_mm > 0:  # a rigid patch bonds the crossing
                shared = self.new(3)
                self.node_r[(name, "row")] = self.node_r[(name, "col")] = shared
            else:
                self.node_r[(name, "row")] = self.new(3)
                if sample.sample.column_beams:
                    self.node_r[(name, "col")] = self.new(3)

    def new(self, n: int) -> list[int]:
        out = list(range(self.count, self.count + n))
        self.count += n
        return out

    def point_dofs(self, name: str, axis: str) -> list[int]:
        """Translation and rotation dofs of a node seen from a row or column beam; -1 at a port."""
        if name in self.node_t:
            return self.node_t[name] + self.node_r[(name, axis)]
        return [-1] * 6

    def chain(self, beam: Beam, n_elements: int, cut: bool) -> list[list[int]]:
        """The dof rows (12 each: start end + far end) of ``n_elements`` elements in a chain along
        ``beam``: its ends on the beam's nodes (or clamped ports), 6 new dofs at every junction in
        between; a ``cut`` beam opens its middle junction (the far half gets 6 dofs of its own).
        Both mechanics models number their beams this way."""
        ends = [self.point_dofs(beam.start, beam.axis)]
        ends += [self.new(6) for _ in range(1, n_elements)]
        ends.append(self.point_dofs(beam.end, beam.axis))
        split = self.new(6) if cut else None
        rows = []
        for j in range(n_elements):
            a = split if split is not None and j == n_elements // 2 else ends[j]
            rows.append(a + ends[j + 1])
        return rows


def build_reduced(
    sample: Sample,
    field_spec: FieldSpec,
    *,
    cut: tuple[str, ...] = (),
    point_masses: tuple[tuple[str, float, float], ...] = (),
    node_joint: str = "pin",
    ds_mm: float = 0.05,
    gravity: bool = True,
    chord_law: ChordLaw | None = None,
) -> Reduced:
    """Condense and assemble. ``point_masses``: (beam name, arc fraction, mass mg)."""
    pm = point_mass_indices(sample, point_masses)
    pairs = build_halves(sample, field_spec, ds_mm, tuple(pm), gravity)
    num = DofNumbering(sample, node_joint, cut)
    halves: list[Half] = []
    dofs: list[list[int]] = []
    for seg, (ha, hb) in zip(sample.beams, pairs, strict=True):
        halves += [ha, hb]
        dofs += num.chain(seg, 2, seg.name in cut)
    dof = np.array(dofs, dtype=np.int64)
    beam_of = np.array([h.beam for h in halves], dtype=np.int64)
    n_dof = num.count
    mass = _assemble_matrix(dof, np.stack([h.mass for h in halves]), n_dof)
    red = Reduced(
        sample, tuple(halves), dof, n_dof, np.array([num.node_t[n] for n in sample.node_names]),
        np.stack([h.k for h in halves]), np.stack([h.chord for h in halves]),
        np.stack([h.load_per_ma for h in halves]), np.stack([h.load_const for h in halves]), beam_of, mass,
        chord_law or ChordLaw(),
    )
    return red


def _assemble_matrix(dof: NDArray[np.int64], blocks: NDArray[np.float64], n: int) -> sp.csr_matrix:
    rows = np.repeat(dof[:, :, None], 12, axis=2)
    cols = np.repeat(dof[:, None, :], 12, axis=1)
    ok = (rows >= 0) & (cols >= 0)
    return sp.csr_matrix((blocks[ok], (rows[ok], cols[ok])), shape=(n, n))


def _element_terms(
    red: Reduced, q: NDArray[np.float64], f_e: NDArray[np.float64], want_hessian: bool, exact: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
    """Energy (H,), gradient (H, 12) and optionally Hessian (H, 12, 12) of every element."""
    du = q[:, 6:9] - q[:, 0:3]
    l0 = np.linalg.norm(red.chord, axis=1)
    e1 = red.chord / l0[:, None]
    c = red.chord + du
    lc = np.linalg.norm(c, axis=1)
    nvec = c / lc[:, None]
    f_s, d1, d2 = phi(red.chord_law, lc - l0, l0)
    corr = f_s - np.einsum("hi,hi->h", e1, du)
    qt = q.copy()
    qt[:, 6:9] += e1 * corr[:, None]
    p = np.einsum("hij,hj->hi", red.k, qt)
    energy = 0.5 * np.einsum("hi,hi->h", qt, p) - np.einsum("hi,hi->h", f_e, q)
    cvec = np.zeros_like(q)
    cvec[:, 0:3] = -(d1[:, None] * nvec - e1)
    cvec[:, 6:9] = d1[:, None] * nvec - e1
    avec = np.zeros_like(q)
    avec[:, 6:9] = e1
    axial = np.einsum("hi,hi->h", avec, p)
    grad = p + cvec * axial[:, None] - f_e
    if not want_hessian:
        return energy, grad, None
    ka = np.einsum("hij,hj->hi", red.k, avec)
    aka = np.einsum("hi,hi->h", avec, ka)
    hess = (
        red.k
        + cvec[:, :, None] * ka[:, None, :]
        + ka[:, :, None] * cvec[:, None, :]
        + aka[:, None, None] * cvec[:, :, None] * cvec[:, None, :]
    )
    # geometric stiffness of the chord: tension only (a compressed chord's negative term would make
    # the tangent indefinite; leaving it out keeps every Newton step a descent step and changes
    # only the convergence rate, never the equilibrium, since the gradient is exact)
    # the softening law's curvature term (axial * phi'' * b b^T, b = ds/dq) likewise only where it
    # is positive
    tension = axial * d1 if exact else np.maximum(axial * d1, 0.0)
    g = (np.eye(3)[None] - nvec[:, :, None] * nvec[:, None, :]) / lc[:, None, None] * tension[:, None, None]
    curv = axial * d2 if exact else np.maximum(axial * d2, 0.0)
    g = g + curv[:, None, None] * nvec[:, :, None] * nvec[:, None, :]
    hess[:, 0:3, 0:3] += g
    hess[:, 6:9, 6:9] += g
    hess[:, 0:3, 6:9] -= g
    hess[:, 6:9, 0:3] -= g
    return energy, grad, hess


@dataclass(frozen=True)
class StaticResult:
    """Equilibrium: global dofs ``q`` (mm / rad), Newton ``iterations``, final step and residual;
    ``settled_by`` says how the state was reached: ``path`` (the quasi-static path, followed to
    its end), ``snap`` (the path met a limit point and the state snapped through to the stable
    state below it), ``descent`` (the overdamped relaxation of the step) or ``dynamics`` (the
    damped dynamics of the step), the last two where the path could not be followed
    (:meth:`metatwin.twin.mechanics.Corotational.settle`)."""

    q: NDArray[np.float64]
    iterations: int
    step_mm: float
    residual_mn: float
    settled_by: str = "path"


def element_loads(red: Reduced, beam_current_ma: NDArray[np.float64]) -> NDArray[np.float64]:
    return red.load_ma * beam_current_ma[red.beam_of][:, None] + red.load_c


class Assembler:
    """Total potential energy, gradient (mN / mN mm) and sparse tangent of the whole model for fixed
    element loads ``f_e`` (H, 12)."""

    def __init__(self, red: Reduced, f_e: NDArray[np.float64]):
        self.red, self.f_e = red, f_e
        idx = red.dof
        self._ok = idx >= 0
        rows = np.repeat(idx[:, :, None], 12, axis=2)
        cols = np.repeat(idx[:, None, :], 12, axis=1)
        self._okm = (rows >= 0) & (cols >= 0)
        self._rc = (rows[self._okm], cols[self._okm])

    def gather(self, qg: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.zeros(self.red.dof.shape)
        out[self._ok] = qg[self.red.dof[self._ok]]
        return out

    def energy(self, qg: NDArray[np.float64]) -> float:
        e, _, _ = _element_terms(self.red, self.gather(qg), self.f_e, False)
        return float(e.sum())

    def terms(self, qg: NDArray[np.float64], exact: bool = False) -> tuple[float, NDArray[np.float64], sp.csc_matrix]:
        """Energy, gradient (n_dof,) and tangent (n_dof, n_dof) at ``qg``; the tangent is the exact
        Hessian with ``exact``, else a positive semi-definite part of it (see ``_element_terms``)."""
        energy_e, grad_e, hess_e = _element_terms(self.red, self.gather(qg), self.f_e, True, exact)
        assert hess_e is not None
        n = self.red.n_dof
        grad = np.bincount(self.red.dof[self._ok], weights=grad_e[self._ok], minlength=n).astype(np.float64)
        hmat = sp.csc_matrix((hess_e[self._okm], self._rc), shape=(n, n))
        return float(energy_e.sum()), grad, hmat


class TangentCache:
    """The last factorised tangent of one model, reused by its next solve (see :func:`solve_static`);
    the corotational solver also keeps the state it belongs to (``q``) and what its predictor
    needs there (``extra``)."""

    def __init__(self) -> None:
        self.lu: Any = None  # a SuperLU (superelements) or a metatwin.twin.statics.ldl.LDL (corot)
        self.q: NDArray[np.float64] | None = None
        self.extra: dict[str, NDArray[np.float64]] = {}


def _newton_direction(hmat: sp.csc_matrix, grad: NDArray[np.float64], cache: TangentCache | None) -> NDArray[
        np.float64]:
    if cache is not None and cache.lu is not None:
        pre = spla.LinearOperator(hmat.shape, matvec=cache.lu.solve, dtype=np.float64)
        x, info = spla.cg(hmat, -grad, M=pre, rtol=1e-12, atol=0.0, maxiter=15)
        if info == 0 and np.all(np.isfinite(x)):
            return np.asarray(x, dtype=np.float64)
    try:
        lu = spla.splu(hmat.tocsc())
    except RuntimeError:  # exactly singular: the caller falls back to a shifted tangent
        return np.full(len(grad), np.nan)
    if cache is not None:
        cache.lu = lu
    return np.asarray(lu.solve(-grad), dtype=np.float64)


def solve_static(
    red: Reduced,
    beam_current_ma: NDArray[np.float64],
    q0: NDArray[np.float64] | None = None,
    *,
    tol_mm: float = 1e-7,
    max_iter: int = 200,
    cache: TangentCache | None = None,
) -> StaticResult:
    """Equilibrium under the given beam currents (mA, ``sample.beams`` order).

    Stops when the largest Newton update of any translation is below ``tol_mm`` (default 0.1 nm:
    the answer is then converged to well below the cameras' resolution, and the same from any
    start), or below 10 ``tol_mm`` when three more updates no longer shrink it (the round-off
    floor of a large deflection). ``cache`` keeps the last factorised tangent between calls: the
    next solve's Newton steps are then conjugate gradients preconditioned by it (a few triangular
    solves instead of a factorisation), with a fresh factorisation whenever that does not converge.
    """
    f_e = element_loads(red, np.asarray(beam_current_ma, dtype=float))
    q = np.zeros(red.n_dof) if q0 is None else np.array(q0, dtype=float)
    asm = Assembler(red, f_e)
    total = asm.energy
    step = np.inf
    res = np.inf
    steps: list[float] = []
    for it in range(1, max_iter + 1):
        e0, grad, hmat = asm.terms(q)
        res = float(np.abs(grad).max())
        try:
            dq = _newton_direction(hmat, grad, cache)
        except RuntimeError as exc:  # singular tangent
            raise DeviceError(f"static solve: singular tangent ({exc})") from None
        if not np.all(np.isfinite(dq)):
            # indefinite/singular tangent (buckling): fall back to a damped step
            hmat = hmat + sp.identity(red.n_dof, format="csc") * float(np.abs(hmat.diagonal()).max()) * 1e-6
            dq = -spla.spsolve(hmat, grad)
        if not red.chord_law.exact and float(np.abs(dq).max()) < 1e-3:
            # a softening chord law makes the dropped terms matter: close to the solution, take the
            # exact Newton step when it is a descent direction (quadratic convergence at a minimum)
            _, _, h_exact = asm.terms(q, exact=True)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                dq_x = -spla.spsolve(h_exact, grad)
            if np.all(np.isfinite(dq_x)) and float(grad @ dq_x) < 0:
                dq = dq_x
        alpha = 1.0
        slope = float(grad @ dq)
        big = float(np.abs(dq).max()) > 1e-4  # line search only far from the solution
        for _ in range(30 if big else 0):
            if total(q + alpha * dq) <= e0 + 1e-4 * alpha * slope + 1e-15 * abs(e0):
                break
            alpha *= 0.5
        q = q + alpha * dq
        step = float(np.abs(dq[red.node_dof.ravel()]).max()) if red.node_dof.size else 0.0
        steps.append(step)
        if step < tol_mm or (len(steps) > 4 and max(steps[-4:]) < 10 * tol_mm and steps[-1] >= min(steps[-4:-1])):
            return StaticResult(q, it, step, res)
    raise DeviceError(
        f"static solve did not converge in {max_iter} Newton iterations (last step {step:.3g} mm)"
    )
