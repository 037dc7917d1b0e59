"""The fine reference's equilibria by Newton on MuJoCo's own rod forces, not by time stepping.

The fine MuJoCo rods (``validation.reference.FineModel``) creep towards equilibrium over ~10^4 steps
(DESIGN.md §7), and the time-stepped settle stops on an extrapolation of that creep. This module
finds the same rods' static equilibrium directly: the unknowns are MuJoCo's own coordinates (every
free vertex's three slides and every unclamped edge's twist hinge) and the Lagrange multipliers of
the model's own equality constraints (the rods' inextensible edges and the crossings' ``connect``),
and the equations are

    qfrc_passive(q) + Q_load(q) + J(q)' mu = 0,      c(q) = 0,

with ``qfrc_passive`` MuJoCo's elastic rod forces (its discrete elastic rods: bending, twist, box
section), ``Q_load`` the follower Lorentz forces on the current edges and the weight of the true
mass (the same ``FineModel.apply_forces`` as the time-stepped settle), and ``c`` / ``J`` the
equality constraints' violation and Jacobian (``efc_pos`` / ``efc_J``). Nothing of the physics is
ours: MuJoCo evaluates every force; only the way to the equilibrium changes. The constraints hold
exactly here (the time-stepped model's soft edges stretch by up to ~0.1%), and no mass scaling is
needed, since the masses play no part in a static equilibrium.

The tangent is MuJoCo's forces differentiated by central differences, cheap because they are
local: a coordinate of a rod's vertex or edge acts only on the coordinates within two vertices of
it on the same rod (tested), so coordinates five vertices apart are perturbed together
(20 colours, 40 evaluations a tangent, whatever the model's size). MuJoCo's rods keep time-parallel
reference frames in ``mjData.plastic``; they are initialised at the rest shape once (one step
without load) and held fixed, so the forces are one function of ``q`` and the tangent is local
(with fresh frames, propagated along the whole rod, every coordinate acts on all that follow it).

Newton (with the constraint Hessian ``d(J' mu)/dq``, the edges' tension stiffness, in the tangent)
follows the load path: from the current state the loads change in steps of the load factor that
double after a quick convergence and halve after a failed one. Each answer's stability is the
inertia of the regularised KKT matrix (negative pivots of its LDL' less the constraint count: the
reduced Hessian's negative eigenvalues, by Sylvester's law and the Schur complement). A load path
stays on stable states, as the device does: where a step's answer is unstable (Newton steps follow
an equilibrium through a bifurcation onto the unstable branch just as well), it is left at that
load by a descent (:meth:`FineStatics.descend`: a kick along the most unstable mode, then implicit
steps of a damped flow, shifted just enough to stay positive definite), and the path goes on from
the stable state reached.

Finer rods are reached by **nested refinement** (:func:`refine`): the load path is followed on
coarse rods, and each answer is carried onto the next finer rods (:func:`transfer`: every edge's
material rotation, from its direction and its twist hinge, interpolated spherically along the rod
and applied to the finer rest shape's pieces) and solved there (:meth:`FineStatics.solve_near`:
pseudo-transient continuation takes out the transferred state's stiff errors, then a Newton
homotopy). A refined answer is the finer rods' own load-path answer (tested), in seconds to
minutes where the finer rods' own path took up to 17 min a current.

``python -m validation.reference_static --out validation/data/fine_static.json`` makes the refinement study
the tests read (one beam at ds 0.2 ... 0.0125 mm, the 2x2 mesh's cases at 0.1 ... 0.0125 mm and
its load-path checks at 0.1 ... 0.025 mm).

Units: mm, mN, mA (MuJoCo's mm-mg-ms model).
"""

from __future__ import annotations

import dataclasses
import itertools
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
import qdldl
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from metatwin.twin.models.device import RodPiece
from validation.reference import FineModel

F64 = NDArray[np.float64]

#: coordinates closer than this many vertices along a rod may share a force row (measured: 2, so
#: two coordinates > 4 apart never do; validation/tests/test_reference_static.py)
REACH = 2
#: central-difference step of the tangent (mm and rad)
FD_STEP = 1e-6
#: Newton is converged when no coordinate moves by more than this (mm or rad) and no constraint is
#: violated by more than ``CONSTRAINT_TOL`` (mm)
STEP_TOL = 1e-9
CONSTRAINT_TOL = 1e-10
MAX_NEWTON = 12
#: a chord attempt's limit of force evaluations (each chord iteration costs one)
MAX_CHORD = 40
#: a chord iteration's tangent is refreshed when an update shrinks by less than this factor
CHORD_RATE = 0.5
#: the smallest step of the load factor before a path is given up
MIN_STEP = 1e-4
#: :meth:`FineStatics.relax`'s first regularising stiffness (mN/mm per slide; a hundredth of it,
#: mN mm/rad, per twist) and its iterations before a homotopy takes over
RELAX_STIFFNESS = 1.0
RELAX_ITERATIONS = 20
#: :meth:`FineStatics.descend`'s kick off a saddle along its unstable mode (mm, the largest slide),
#: its largest slide per step (mm) and its limit of steps
DESCENT_KICK_MM = 1e-3
#: the first shift of its search for a shift that makes the tangent positive definite (mN/mm in the
#: slides' metric; raised x4 until it does)
DESCENT_SHIFT = 1e-6
DESCENT_STEP_MM = 0.2
DESCENT_ITERATIONS = 80


@dataclass(frozen=True)
class StaticResult:
    """An equilibrium: node heights ``node_z_mm`` (of ``FineModel.nodes``), its coordinates and
    multipliers, whether Newton converged, the largest force residual (mN), the reduced Hessian's
    negative eigenvalues (0: a stable state), load steps, Newton iterations (each one evaluation of
    the forces; a tangent costs 40 more) and wall time."""

    node_z_mm: F64
    q: F64
    mu: F64
    current_ma: F64
    converged: bool
    residual_mn: float
    negative_eigenvalues: int
    load_steps: int
    newton: int
    wall_s: float
    #: the node heights of the saddle (or of the unsettled point next to one) that this answer was
    #: reached from by :meth:`FineStatics.stabilise` (None: it was not)
    saddle_z_mm: F64 | None = None
    #: the descents from unstable states along the load path (:meth:`FineStatics.solve`) and off
    #: the answer (:meth:`FineStatics.stabilise`)
    descents: int = 0


class FineStatics:
    """Static equilibria of a :class:`validation.reference.FineModel`'s rods (see the module docstring).
    The model's ``data`` is this object's workspace: it holds the last evaluated state."""

    def __init__(self, fine: FineModel):
        self.fine = fine
        m, d = fine.model, fine.data
        kinds = (mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE)
        if m.nq != m.nv or not np.all(np.isin(m.jnt_type, kinds)):
            raise ValueError("FineStatics: expected a model of slide and hinge joints only (the fine rods)")
        self.q_rest = m.qpos0.copy()
        mujoco.mj_resetData(m, d)
        d.xfrc_applied[:] = 0.0
        mujoco.mj_step(m, d)  # initialises the rods' time-parallel frames at the rest shape
        self.plastic = d.plastic.copy()
        self._eval(self.q_rest)
        self.ne = int(d.ne)
        #: tangents computed so far (each 40 force evaluations)
        self.tangents = 0
        self._last_tangent: tuple[sp.csc_matrix, sp.csr_matrix] | None = None  # the last one factorised
        self._vertex_maps()
        self._colours()

    # --- structure -------------------------------------------------------------------------------

    def _vertex_maps(self) -> None:
        """Per free vertex body: its three slide dofs and the rotation R from them to world axes
        (generalised force = R' F)."""
        m, d = self.fine.model, self.fine.data
        bodies = [b for b in range(m.nbody) if m.body_jntnum[b] == 3]
        self._vbody = np.array(bodies, dtype=np.int64)
        self._vdof = np.array([np.arange(m.body_dofadr[b], m.body_dofadr[b] + 3) for b in bodies], dtype=np.int64)
        jac = np.zeros((3, m.nv))
        rot = []
        for b, dofs in zip(bodies, self._vdof, strict=True):
            mujoco.mj_jacBody(m, d, jac, None, b)
            rot.append(jac[:, dofs].copy())
        self._vrot = np.array(rot)
        self._vrest = np.array(d.xpos[self._vbody])  # (the model is at q_rest here)
        #: every rod's vertices at rest as compiled (the MJCF's points are rounded to 1e-6 mm)
        self.rest_shapes = self.fine.vertex_positions()

    def _colours(self) -> None:
        """Each dof's rod and position along it (vertex j at j, edge e's twist at e + 0.5), the
        sparsity pattern (rows within REACH on the same rod) and colour groups of dofs whose
        patterns do not overlap."""
        m = self.fine.model
        rod_of: list[str] = []
        pos = np.zeros(m.nv)
        kind = np.zeros(m.nv, dtype=np.int64)
        last_edge: dict[str, int] = {}
        for j in range(m.nv):
            jnt = m.dof_jntid[j]
            if m.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_SLIDE:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.dof_bodyid[j])
                rod, v = name.rsplit("_", 1)
                rod_of.append(rod)
                pos[j] = float(v)
                kind[j] = j - m.body_dofadr[m.dof_bodyid[j]]
                last_edge[rod] = max(last_edge.get(rod, 0), int(v))  # the last vertex with dofs
            else:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jnt)
                hit = re.fullmatch(r"(.+)_twist(?:_(\d+))?", name or "")
                if hit is None:
                    raise ValueError(f"FineStatics: unexpected hinge joint {name!r}")
                rod_of.append(hit.group(1))
                pos[j] = float(hit.group(2)) + 0.5 if hit.group(2) is not None else -1.0
                kind[j] = 3
        for j in range(m.nv):  # '<rod>_twist' is a free last edge's, between the last two vertices
            if pos[j] < 0:
                pos[j] = last_edge[rod_of[j]] - 0.5
        rods = sorted(set(rod_of))
        rod_id = np.array([rods.index(r) for r in rod_of])
        #: per dof: its rod's name, place along the rod (vertex j at j, edge e at e + 0.5), and kind
        #: (0-2: a vertex's slide, 3: an edge's twist)
        self.dof_rod, self.dof_pos, self.dof_kind = np.array(rod_of), pos, kind
        # pattern: same rod, |pos_i - pos_j| <= REACH
        rows, cols = [], []
        for r in range(len(rods)):
            idx = np.flatnonzero(rod_id == r)
            order = idx[np.argsort(pos[idx])]
            p = pos[order]
            lo = np.searchsorted(p, p - REACH - 1e-9, side="left")
            hi = np.searchsorted(p, p + REACH + 1e-9, side="right")
            for c, a, b in zip(order, lo, hi, strict=True):
                rows.append(order[a:b])
                cols.append(np.full(b - a, c))
        self._prow = np.concatenate(rows)
        self._pcol = np.concatenate(cols)
        colour = kind * 5 + (np.floor(pos).astype(np.int64) % 5)
        self._groups = [np.flatnonzero(colour == c) for c in np.unique(colour)]
        #: per group, which pattern entries its columns fill (fixed, so not searched every tangent)
        self._group_entries = [np.flatnonzero(np.isin(self._pcol, g)) for g in self._groups]

    # --- evaluations -----------------------------------------------------------------------------

    def _eval(self, q: F64) -> None:
        m, d = self.fine.model, self.fine.data
        d.qpos[:] = q
        d.qvel[:] = 0.0
        d.plastic[:] = self.plastic
        mujoco.mj_fwdPosition(m, d)
        mujoco.mj_fwdVelocity(m, d)

    def _constraints(self) -> tuple[F64, sp.csr_matrix]:
        m, d = self.fine.model, self.fine.data
        ne = self.ne
        if mujoco.mj_isSparse(m):
            nnz, adr = d.efc_J_rownnz[:ne], d.efc_J_rowadr[:ne]
            starts = np.cumsum(nnz) - nnz  # each row's first entry in the compressed arrays below
            idx = np.repeat(adr - starts, nnz) + np.arange(int(nnz.sum()))
            jac = sp.csr_matrix((d.efc_J[idx], d.efc_J_colind[idx], np.r_[0, np.cumsum(nnz)]), shape=(ne, m.nv))
        else:
            jac = sp.csr_matrix(d.efc_J.reshape(-1, m.nv)[:ne])
        return d.efc_pos[:ne].copy(), jac

    def residual(self, q: F64, mu: F64, current_ma: F64, weight: float = 1.0) -> tuple[F64, F64]:
        """Force residual (nv,) mN or mN mm, and constraint violations (ne,) mm, at ``q`` with
        multipliers ``mu`` under the beam currents (mA) and ``weight`` times the rods' weight."""
        fine = self.fine
        d = fine.data
        self._eval(q)
        fine.apply_forces(current_ma)  # the same loads as the time-stepped settle
        ext = d.xfrc_applied[self._vbody, :3] - (1.0 - weight) * fine.weight_mn[self._vbody]
        gen = np.zeros(fine.model.nv)
        gen[self._vdof] = np.einsum("nij,ni->nj", self._vrot, ext)
        c, jac = self._constraints()
        r = d.qfrc_passive + gen + jac.T @ mu
        return r, c

    def tangent(self, q: F64, mu: F64, current_ma: F64, weight: float = 1.0) -> tuple[sp.csc_matrix, sp.csr_matrix]:
        """``A = -dR/dq`` (sparse, by coloured central differences) and the constraint Jacobian."""
        nv = self.fine.model.nv
        vals = np.zeros(len(self._prow))
        for g, sel in zip(self._groups, self._group_entries, strict=True):
            qp, qm = q.copy(), q.copy()
            qp[g] += FD_STEP
            qm[g] -= FD_STEP
            rp, _ = self.residual(qp, mu, current_ma, weight)
            rm, _ = self.residual(qm, mu, current_ma, weight)
            vals[sel] = -(rp - rm)[self._prow[sel]] / (2 * FD_STEP)
        a = sp.csc_matrix((vals, (self._prow, self._pcol)), shape=(nv, nv))
        self._eval(q)  # the constraint Jacobian at q itself (no loads needed)
        _, jac = self._constraints()
        return a, jac

    def node_z_mm(self, q: F64) -> F64:
        self._eval(q)
        return np.array(self.fine.data.xpos[self.fine.node_body, 2])

    # --- solves ----------------------------------------------------------------------------------

    def _residual(self, q: F64, mu: F64, load: _Load) -> tuple[F64, F64]:
        r, c = self.residual(q, mu, load.current_ma, load.weight)
        if load.offset is not None:
            r, c = r - load.offset[0], c - load.offset[1]
        return r, c

    def _factor(self, q: F64, mu: F64, load: _Load) -> spla.SuperLU | None:
        self.tangents += 1
        a, jac = self.tangent(q, mu, load.current_ma, load.weight)  # (an offset is constant: no part of it)
        self._last_tangent = (a, jac)
        try:
            return spla.splu(sp.bmat([[a, jac.T], [jac, None]], format="csc"))
        except RuntimeError:  # singular
            return None

    def _newton(self, q: F64, mu: F64, load: _Load, lu: spla.SuperLU | None,
                chord: bool) -> tuple[F64, F64, bool, int, int, spla.SuperLU | None]:
        """Newton's method from ``(q, mu)``; with ``chord``, the factorisation ``lu`` (if any) is
        reused until an update shrinks by less than ``CHORD_RATE``, else every iteration has a
        fresh tangent. Returns the state, whether it converged, the force evaluations and the
        tangents it took, and the last factorisation (for the next load step)."""
        nv = len(q)
        prev = first = np.inf
        tangents = 0
        limit = MAX_CHORD if chord else MAX_NEWTON
        if not chord:
            lu = None
        for it in range(1, limit + 1):
            r, c = self._residual(q, mu, load)
            fresh = lu is None
            if lu is None:
                lu, tangents = self._factor(q, mu, load), tangents + 1
                if lu is None:
                    return q, mu, False, it, tangents, None
            sol = lu.solve(np.r_[r, -c])
            size = float(np.abs(sol[:nv]).max()) if np.all(np.isfinite(sol)) else np.inf
            if not np.isfinite(size) or size > 10 * min(first, 1.0):
                if fresh:
                    return q, mu, False, it, tangents, None
                lu, prev = None, np.inf  # a stale tangent: refresh it and try again from here
                continue
            q, mu = q + sol[:nv], mu - sol[nv:]
            first = min(first, size)
            if size < STEP_TOL and float(np.abs(c).max()) < CONSTRAINT_TOL * 1e3:
                _, c = self._residual(q, mu, load)
                if float(np.abs(c).max()) < CONSTRAINT_TOL:
                    return q, mu, True, it, tangents, lu
            if not chord or size > CHORD_RATE * prev:
                lu = None
            prev = size
        return q, mu, False, limit, tangents, None

    def negative_eigenvalues(self, q: F64, mu: F64, current_ma: F64) -> int:
        """Negative eigenvalues of the reduced Hessian at ``(q, mu)`` (0: stable)."""
        a, jac = self.tangent(q, mu, current_ma)
        return self._negatives(a, jac, 0.0)

    def _negatives(self, a: sp.csc_matrix, jac: sp.csr_matrix, shift: float) -> int:
        """Negative eigenvalues of the reduced ``sym(a) + shift D`` (``D``: :meth:`_relax_scale`):
        the negative pivots of the regularised KKT matrix's LDL' less the constraint count."""
        a = 0.5 * (a + a.T) + shift * self._relax_scale()
        delta = 1e-10 * float(abs(a).max())
        # (every column needs its diagonal entry in QDLDL's elimination tree: a coordinate with no
        # stiffness at all, e.g. a twist at rest, gets 1e-4 of the constraints' regularisation)
        for tiny in (1e-4 * delta, delta):  # (the second where a pivot vanished: a zero eigenvalue)
            kkt = sp.bmat([[a + tiny * sp.eye(a.shape[0]), jac.T], [jac, -delta * sp.eye(self.ne)]], format="csc")
            upper = sp.triu(kkt, format="csc")
            upper.sort_indices()
            try:
                _, d, _ = qdldl.Solver(upper).factors()
            except RuntimeError:
                continue
            return int(np.sum(np.asarray(d) < 0)) - self.ne
        raise RuntimeError("FineStatics: the KKT matrix has no LDL' factorisation (a singular tangent)")

    def unstable_modes(self, q: F64, mu: F64, current_ma: F64, weight: float = 1.0) -> tuple[F64, F64]:
        """The negative eigenvalues of the reduced Hessian at ``(q, mu)``, most negative first,
        and their eigenvectors (columns, coordinates only): ``S v = lambda D v`` with ``J v = 0``,
        ``S`` the tangent's symmetric part (as in :meth:`negative_eigenvalues`; the Lorentz loads
        follow the rods; its skew part is ~3e-8 of it on the 2x2), ``D`` 1 per slide and 0.01
        per twist (:meth:`_relax_scale`). By shift-invert Lanczos on the KKT matrix with the
        metric ``diag(D, 0)``, shifted below every eigenvalue (the shift is raised x4 from
        ``DESCENT_SHIFT`` until ``S + shift D`` is positive definite on the constraints), so the
        eigenvalues nearest the shift are the negative ones however far from zero they lie."""
        return self._unstable_modes(*self.tangent(q, mu, current_ma, weight))

    def _unstable_modes(self, a: sp.csc_matrix, jac: sp.csr_matrix) -> tuple[F64, F64]:
        """:meth:`unstable_modes` of the tangent ``a`` and constraint Jacobian ``jac``."""
        count = self._negatives(a, jac, 0.0)
        if count <= 0:
            return np.zeros(0), np.zeros((a.shape[0], 0))
        shift = DESCENT_SHIFT
        while self._negatives(a, jac, shift) > 0:
            shift *= 4.0
        kkt = sp.bmat([[0.5 * (a + a.T), jac.T], [jac, None]], format="csc")
        metric = sp.block_diag([self._relax_scale(), sp.csc_matrix((self.ne, self.ne))], format="csc")
        start = np.random.default_rng(0).normal(size=kkt.shape[0])  # (ARPACK's own start is random)
        vals, vecs = spla.eigsh(kkt, k=count, M=metric, sigma=-shift, which="LM", v0=start)
        order = np.argsort(vals)
        keep = order[vals[order] < 0]
        return vals[keep], vecs[: a.shape[0], keep]

    def solve(self, current_ma: F64, start: StaticResult | None = None, first_step: float = 0.25) -> StaticResult:
        """The equilibrium under ``current_ma`` (mA, ``sample.beams`` order) and the weight, reached
        from ``start`` (an earlier answer of this object; None: the unloaded rest shape, with every
        load, weight included, growing together) along a load path of adaptive steps that stays on
        stable states (``_follow``'s ``stay_stable``)."""
        t0 = time.perf_counter()
        cur = np.asarray(current_ma, dtype=float)
        if start is None:
            q, mu, cur0, w0 = self.q_rest.copy(), np.zeros(self.ne), np.zeros_like(cur), 0.0
        else:
            q, mu, cur0, w0 = start.q.copy(), start.mu.copy(), start.current_ma, 1.0
        return self._follow(q, mu, lambda t: _Load(cur0 + t * (cur - cur0), w0 + t * (1.0 - w0)), cur, first_step, t0,
                            stay_stable=True)

    def relax(self, q: F64, mu: F64, current_ma: F64,
              iterations: int = RELAX_ITERATIONS) -> tuple[F64, F64, bool, int]:
        """Pseudo-transient continuation from ``(q, mu)`` under ``current_ma`` (and the weight):
        Newton steps on ``A + lambda D`` (``D``: 1 per slide, 0.01 per twist), with ``lambda``
        from ``RELAX_STIFFNESS`` shrinking as the residual does (switched evolution relaxation)
        and growing tenfold on a step that more than doubles it. It takes out the stiff errors
        of a state that is not an equilibrium (a transferred one's: edge stretches, in-plane kinks)
        without the soft modes running off, and ends in Newton's method where the residual has
        gone. Returns the state, whether it converged (``STEP_TOL``, ``CONSTRAINT_TOL``) and the
        force evaluations it took."""
        nv = len(q)
        scale = self._relax_scale()
        lam = RELAX_STIFFNESS
        r, c = self.residual(q, mu, current_ma)
        norm, evals = float(np.abs(r).max()), 1
        for _ in range(iterations):
            a, jac = self.tangent(q, mu, current_ma)
            self.tangents += 1
            while True:
                try:
                    sol = spla.splu(sp.bmat([[a + lam * scale, jac.T], [jac, None]], format="csc")).solve(np.r_[r, -c])
                except RuntimeError:  # singular
                    sol = np.full(nv + self.ne, np.nan)
                q1, mu1 = q + sol[:nv], mu - sol[nv:]
                r1, c1 = self.residual(q1, mu1, current_ma) if np.all(np.isfinite(sol)) else (sol, sol)
                evals += 1
                norm1 = float(np.abs(r1).max())
                if np.isfinite(norm1) and norm1 <= 2.0 * norm:
                    break
                lam *= 10.0
                if lam > 1e6 * RELAX_STIFFNESS:
                    return q, mu, False, evals
            size = float(np.abs(sol[:nv]).max())
            lam *= max(norm1 / norm, 0.01)
            q, mu, r, c, norm = q1, mu1, r1, c1, norm1
            if size < STEP_TOL and float(np.abs(c).max()) < CONSTRAINT_TOL:
                return q, mu, True, evals
        return q, mu, False, evals

    def descend(self, q: F64, mu: F64, current_ma: F64, kick_mm: float = DESCENT_KICK_MM,
                iterations: int = DESCENT_ITERATIONS, weight: float = 1.0,
                tangent: tuple[sp.csc_matrix, sp.csr_matrix] | None = None) -> tuple[F64, F64, bool, int]:
        """From an unstable state ``(q, mu)`` (a saddle, or a point near one that Newton's method
        did not settle) to a stable equilibrium: a kick of ``kick_mm`` (the largest slide) along
        its most unstable mode (:meth:`unstable_modes`, signed so that its largest slide is
        positive; no kick where none is found), then implicit steps of the damped flow
        ``D dq/dt = R(q)`` (Newton on ``A + lambda D``, ``D``: :meth:`_relax_scale`), with twice the
        smallest ``lambda`` of ``lambda / 4, lambda, 4 lambda, ...`` that leaves ``A + lambda D``
        positive definite on the constraints (the inertia of its KKT matrix). So an unstable mode
        grows by about 2x a step and no step is drawn back to the saddle, and where ``A`` is
        positive definite ``lambda`` halves each step and the steps become Newton's. No step moves
        a slide by more than ``DESCENT_STEP_MM``. Returns the state, whether it converged
        (``STEP_TOL``, ``CONSTRAINT_TOL``; at a point where ``A + lambda D`` is positive definite
        for a ``lambda`` that has gone to nearly zero: a stable equilibrium, which
        :meth:`stabilise` checks) and the steps it took (each one tangent). Under ``current_ma``
        (mA) and ``weight`` times the rods' weight; ``tangent``: :meth:`tangent` at ``(q, mu)`` where
        the caller has it already."""
        nv = len(q)
        slides = self.dof_kind < 3
        lam = DESCENT_SHIFT
        vals, vecs = self._unstable_modes(*(tangent or self.tangent(q, mu, current_ma, weight)))
        if len(vals):
            v = vecs[:, 0] / vecs[slides, 0][np.argmax(np.abs(vecs[slides, 0]))]
            q, lam = q + kick_mm * v, -2.0 * float(vals[0])
        scale = self._relax_scale()
        for it in range(1, iterations + 1):
            r, c = self.residual(q, mu, current_ma, weight)
            a, jac = self.tangent(q, mu, current_ma, weight)
            self.tangents += 1
            lam /= 4.0
            while self._negatives(a, jac, lam) > 0:
                lam *= 4.0
            lam *= 2.0
            sol = spla.splu(sp.bmat([[a + lam * scale, jac.T], [jac, None]], format="csc")).solve(np.r_[r, -c])
            size = float(np.abs(sol[:nv]).max())
            f = min(1.0, DESCENT_STEP_MM / size)
            q, mu = q + f * sol[:nv], mu - f * sol[nv:]
            if size < STEP_TOL and float(np.abs(c).max()) < CONSTRAINT_TOL:
                return q, mu, True, it
        return q, mu, False, iterations

    def stabilise(self, found: StaticResult, rounds: int = 3) -> StaticResult:
        """``found`` where its tangent has no negative eigenvalue; else (a saddle, or a point
        next to one that Newton's method did not settle) the stable equilibrium that
        :meth:`descend` reaches from it (tried again from where a descent ends unstable, up to
        ``rounds`` times), with ``saddle_z_mm`` holding ``found``'s node heights and the costs
        added up. (An answer that did not converge where the tangent is positive definite stays
        as it is: a failed path, not a saddle.)"""
        out = found
        for _ in range(rounds):
            if out.negative_eigenvalues == 0:
                break
            t0 = time.perf_counter()
            q, mu, done, evals = self.descend(out.q, out.mu, out.current_ma)
            nxt = self._result(q, mu, out.current_ma, done, out.load_steps, out.newton + evals, t0)
            out = dataclasses.replace(nxt, wall_s=out.wall_s + nxt.wall_s, saddle_z_mm=found.node_z_mm,
                                      descents=out.descents + 1)
        return out

    def _relax_scale(self) -> sp.dia_matrix:
        return sp.diags(np.where(self.dof_kind < 3, 1.0, 0.01))

    def solve_near(self, q0: F64, current_ma: F64) -> StaticResult:
        """The equilibrium under ``current_ma`` (and the weight) next to ``q0``, a state that is
        not one of this model's equilibria (e.g. :func:`transfer`'s of another resolution's
        answer): :meth:`relax` from it, and where that has not converged, a Newton homotopy from
        where it got to, ``R(q) - (1 - t) R(q1) = 0`` followed from ``t = 0`` (where ``q1`` is
        the answer) to 1 in the adaptive steps of :meth:`solve`."""
        t0 = time.perf_counter()
        cur = np.asarray(current_ma, dtype=float)
        q, mu, done, evals = self.relax(np.asarray(q0, dtype=float).copy(), np.zeros(self.ne), cur)
        if done:
            return self._result(q, mu, cur, True, 0, evals, t0)
        r0, c0 = self.residual(q, mu, cur)
        out = self._follow(q, mu, lambda t: _Load(cur, 1.0, ((1.0 - t) * r0, (1.0 - t) * c0)), cur, 1.0, t0)
        return dataclasses.replace(out, newton=out.newton + evals)

    def _follow(self, q: F64, mu: F64, load_at: Callable[[float], _Load], cur: F64, first_step: float,
                t0: float, stay_stable: bool = False) -> StaticResult:
        """Follow the equilibria of ``load_at(t)`` from ``(q, mu)`` (one of ``load_at(0)``'s) to
        ``t = 1`` in adaptive steps. With ``stay_stable`` (a load path, whose states the device
        passes through), each step's answer is checked for stability by the inertia of the last
        tangent factorised (no extra evaluations), and where the path has passed a bifurcation or a
        limit point onto an unstable branch, by a fresh tangent, it is left there, at that load, by
        :meth:`descend` (the device leaves an unstable state where it becomes one) and followed on
        from the stable state reached."""
        lam, step, steps, newton, ok, descents = 0.0, first_step, 0, 0, True, 0
        lu: spla.SuperLU | None = None
        last: tuple[float, F64, F64] | None = None  # the previous path point, for a secant predictor
        while lam < 1.0 and step >= MIN_STEP:
            t = min(1.0, lam + step)
            load = load_at(t)
            qp, mup = q, mu
            if last is not None:  # predict along the secant of the last two path points
                f = (t - lam) / (lam - last[0])
                qp, mup = q + f * (q - last[1]), mu + f * (mu - last[2])
            q1, mu1, ok, its, tangents, lu1 = self._newton(qp, mup, load, lu, chord=True)  # the cheap try
            newton += its
            if not ok:  # full Newton from the last point (the predictor can overshoot a bend of the path)
                q1, mu1, ok, its, tangents, lu1 = self._newton(q, mu, load, None, chord=False)
                newton += its
            if ok and stay_stable and self._last_tangent is not None and self._negatives(*self._last_tangent, 0.0) > 0:
                a, jac = self.tangent(q1, mu1, load.current_ma, load.weight)
                if self._negatives(a, jac, 0.0) > 0:
                    q1, mu1, ok, its = self.descend(q1, mu1, load.current_ma, weight=load.weight, tangent=(a, jac))
                    newton, descents = newton + its, descents + 1
                    if ok:
                        q, mu, lam, steps, lu, last = q1, mu1, t, steps + 1, None, None
                        continue
                    return self._result(q1, mu1, cur, False, steps, newton, t0, descents)
            if ok:
                last = (lam, q, mu)
                q, mu, lam, steps, lu = q1, mu1, t, steps + 1, lu1
                if tangents <= 3:
                    step *= 2
            else:
                step /= 2
                lu = None
        return self._result(q, mu, cur, lam >= 1.0, steps, newton, t0, descents)

    def _result(self, q: F64, mu: F64, cur: F64, done: bool, steps: int, newton: int, t0: float,
                descents: int = 0) -> StaticResult:
        r, _ = self.residual(q, mu, cur)
        neg = self.negative_eigenvalues(q, mu, cur)
        return StaticResult(self.node_z_mm(q), q, mu, cur.copy(), done, float(np.abs(r).max()), neg, steps, newton,
                            time.perf_counter() - t0, descents=descents)


@dataclass(frozen=True)
class _Load:
    """The loads of a path point: beam currents (mA), the weight's factor, and a constant residual
    (force, constraint) taken off the equations (a homotopy's; None: none)."""

    current_ma: F64
    weight: float
    offset: tuple[F64, F64] | None = None


# --- between resolutions -------------------------------------------------------------------------

def rod_parameter(rod: RodPiece) -> F64:
    """Each point's place along ``rod``: the rank of its beam within the rod plus the point's arc
    fraction within that beam, the same point of the same centre line at every resolution (a
    node shared by two beams is the first's 1 and the next's 0)."""
    beams = list(dict.fromkeys(rod.beam.tolist()))  # in order of appearance
    rank = np.array([beams.index(b) for b in rod.beam.tolist()], dtype=float)
    return rank + rod.frac


def _transport(a: F64, b: F64) -> Rotation:
    """The smallest rotations taking the unit vectors ``a`` (n, 3) onto ``b`` (parallel transport)."""
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(sin, np.einsum("ij,ij->i", a, b))
    unit = np.divide(axis, sin[:, None], out=np.zeros_like(axis), where=sin[:, None] > 1e-300)
    return Rotation.from_rotvec(unit * angle[:, None])


def _unit(v: F64) -> F64:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def edge_rotations(rest: F64, moved: F64, twist: F64) -> Rotation:
    """Each edge's rotation from its rest frame to its material frame now: the twist (rad) about
    the edge's present direction after the parallel transport of its rest direction onto it (the
    hinge angle is the material frame's turn from that of the reference frame, transported from
    the rest; the rods' ``plastic`` frames are held at the rest shape's)."""
    t0, t = _unit(np.diff(rest, axis=0)), _unit(np.diff(moved, axis=0))
    return Rotation.from_rotvec(t * twist[:, None]) * _transport(t0, t)


def _rod_transfer(p_old: F64, rest_old: F64, moved_old: F64, twist_old: F64, p_new: F64,
                  rest_new: F64) -> tuple[F64, F64]:
    """One rod's vertex positions and edge twists at the points ``p_new`` (:func:`rod_parameter`)
    of the rest shape ``rest_new``, from another resolution's state: the material rotations of the
    old edges, interpolated along the rod (spherically, between edge middles), carry the new rest
    shape's pieces rigidly from the old vertices on either side, blended linearly between them."""
    rot = edge_rotations(rest_old, moved_old, twist_old)
    mid_old = 0.5 * (p_old[1:] + p_old[:-1])
    slerp = Slerp(mid_old, rot)

    def at(p: F64) -> Rotation:
        return slerp(np.clip(p, mid_old[0], mid_old[-1]))

    k = np.clip(np.searchsorted(p_old, p_new, side="right") - 1, 0, len(p_old) - 2)
    w = ((p_new - p_old[k]) / (p_old[k + 1] - p_old[k]))[:, None]
    ahead = moved_old[k] + at(0.5 * (p_old[k] + p_new)).apply(rest_new - rest_old[k])
    behind = moved_old[k + 1] + at(0.5 * (p_new + p_old[k + 1])).apply(rest_new - rest_old[k + 1])
    x = (1.0 - w) * ahead + w * behind
    # each new edge's twist: its interpolated rotation, turned to the edge's direction as built,
    # less the parallel transport of its rest direction onto it: a turn about the rest direction
    t0, t = _unit(np.diff(rest_new, axis=0)), _unit(np.diff(x, axis=0))
    r = at(0.5 * (p_new[1:] + p_new[:-1]))
    r = _transport(r.apply(t0), t) * r
    turn = (_transport(t0, t).inv() * r).as_rotvec()
    return x, np.einsum("ij,ij->i", turn, t0)


def transfer(src: FineStatics, q: F64, dst: FineStatics) -> F64:
    """``dst``'s coordinates of the state ``q`` of ``src``, a model of the same rods at another
    resolution (:func:`_rod_transfer` per rod). Not an equilibrium of ``dst``;
    :meth:`FineStatics.solve_near` finds the one next to it."""
    src._eval(q)
    moved = dict(zip((r.name for r in src.fine.rods), src.fine.vertex_positions(), strict=True))
    old = {r.name: (r, x0) for r, x0 in zip(src.fine.rods, src.rest_shapes, strict=True)}
    if set(old) != {r.name for r in dst.fine.rods}:
        raise ValueError("transfer: the two models do not have the same rods")
    out = dst.q_rest.copy()
    m = dst.fine.model
    index = {int(b): i for i, b in enumerate(dst._vbody)}
    for rod, rest in zip(dst.fine.rods, dst.rest_shapes, strict=True):
        rod_old, rest_old = old[rod.name]
        twist_old = np.zeros(len(rest_old) - 1)  # a clamped edge has no twist
        sel = (src.dof_rod == rod.name) & (src.dof_kind == 3)
        twist_old[np.floor(src.dof_pos[sel]).astype(np.int64)] = q[sel]
        x, twist = _rod_transfer(rod_parameter(rod_old), rest_old, moved[rod.name], twist_old, rod_parameter(rod),
                                 rest)
        for j in range(len(rod.points)):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{rod.name}_{j}")
            if (i := index.get(b)) is not None:
                out[dst._vdof[i]] = np.linalg.solve(dst._vrot[i], x[j] - dst._vrest[i])
        sel = np.flatnonzero((dst.dof_rod == rod.name) & (dst.dof_kind == 3))
        out[sel] = twist[np.floor(dst.dof_pos[sel]).astype(np.int64)]
    return out


# --- reference data ------------------------------------------------------------------------------

#: the fine rods' default resolution for equilibria (mm): halving it changes the beam's answer by
#: at most 1.2% up to 27.5 mA (the requirement is < 2%; validation/data/fine_static.json)
DEFAULT_DS_MM = 0.025
#: the rod edge lengths of the static beam reference (mm), coarsest first, down to half the
#: default: its load path is followed at the first, and every answer refined onto the others in
#: turn (:func:`refine`; ~5 min in all; 0.00625 mm takes 6-23 min a current)
BEAM_DS_MM: tuple[float, ...] = (0.2, 0.1, 0.05, 0.025, 0.0125)
#: the static 2x2 mesh reference's: its load paths are followed at the first (5.5-8 min a path), and
#: every answer is refined onto the others in turn (:func:`refine`, 0.5-1 min each)
MESH_DS_MM: tuple[float, ...] = (0.1, 0.05, 0.025, 0.0125)
#: the load-path checks' (down to the default resolution; paths at 0.1 mm, 0.5-9 min each)
PATHS_DS_MM: tuple[float, ...] = (0.1, 0.05, 0.025)
#: the load-path checks of the time-stepped reference (``validation/data/fine_paths_2x2.json``):
#: (target volts, the index of the random drive of ``default_rng(0)`` the via path starts from)
MESH_PATHS: tuple[tuple[tuple[float, ...], int], ...] = (
    ((3.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0), 2),
    ((2.0, 2.0, 0.0, 0.0, 0.0, 0.0, 2.0, 2.0), 5),
    ((2.0, 2.0, 0.0, 0.0, 0.0, 0.0, 2.0, 2.0), 2),
)


def refine(models: list[FineStatics], first: StaticResult, current_ma: F64) -> list[StaticResult]:
    """``first`` (an answer of ``models[0]``) and its refinements onto each of ``models[1:]`` in
    turn (:func:`transfer`, then :meth:`FineStatics.solve_near` from there, and where that ends
    in a saddle, :meth:`FineStatics.stabilise`)."""
    out = [first]
    for src, dst in itertools.pairwise(models):
        out.append(dst.stabilise(dst.solve_near(transfer(src, out[-1].q, dst), current_ma)))
    return out


def beam_cases(ds_mm: tuple[float, ...],
               currents_ma: tuple[float, ...] = (0.05, 0.5, 5.0, 27.5)) -> list[dict[str, object]]:
    """Static equilibria of one beam of the ``1x8-beams`` preset (row 3, no gravity; the fine
    reference's single-beam case) under several currents, each solved from the previous one at
    the first resolution of ``ds_mm`` and refined onto the others in turn: one entry per
    resolution."""
    from metatwin.core.samples import get_sample
    from metatwin.twin.actuation.field import FieldSpec
    from validation.fidelity import beam_currents_for
    from validation.reference import FineSettings

    sample = get_sample("1x8-beams")
    models = [FineStatics(FineModel(sample, FieldSpec(), FineSettings(ds_mm=ds, gravity=False, mass_scale=1.0),
                                    only_chains=("row3",))) for ds in ds_mm]
    k = models[0].fine.nodes.index(sample.node_names.index("n3_0"))
    cases: list[list[dict[str, object]]] = [[] for _ in ds_mm]
    last = None
    for i in currents_ma:
        cur = beam_currents_for(sample, "row3", i)
        last = models[0].solve(cur, start=last)
        for ds, r, out in zip(ds_mm, refine(models, last, cur), cases, strict=True):
            out.append(_case({"current_ma": i}, r, float(r.node_z_mm[k])))
            print(f"ds {ds} mm, {i} mA: {r.node_z_mm[k]:.5f} mm ({r.load_steps} load steps, "
                  f"{r.newton} Newton iterations, {r.wall_s:.0f} s)", flush=True)
    return [{"sample": "1x8-beams", "chain": "row3", "node": "n3_0", "ds_mm": ds, "path_ds_mm": ds_mm[0],
             "dofs": m.fine.model.nv, "constraints": m.ne, "cases": c} for ds, m, c in zip(ds_mm, models, cases,
                                                                                           strict=True)]


def mesh_cases(ds_mm: tuple[float, ...], what: str = "cases",
               sample_name: str = "2x2-nonlinear") -> list[dict[str, object]]:
    """Static equilibria of a whole mesh (gravity on), followed along their load paths at the
    first resolution of ``ds_mm`` and refined onto the others in turn; node heights relative to
    the 0 V state of the same resolution (mm). One entry per resolution, with ``what``:

    - ``cases``: each of ``validation.reference.MESH_VOLTS_2X2`` from the 0 V state;
    - ``paths``: the load-path checks (``MESH_PATHS``): the random via drive from the 0 V
      state (``via``), the target from there (``via_step``; quasi-statically, so it is also the
      slow ramp's end) and from the 0 V state (``direct``).
    """
    from metatwin.core.samples import get_sample
    from metatwin.twin.actuation.field import FieldSpec
    from validation.fidelity import PathSpec
    from validation.reference import MESH_VOLTS_2X2, FineSettings

    if what not in ("cases", "paths"):
        raise ValueError(f"mesh_cases: what is 'cases' or 'paths', got {what!r}")
    sample = get_sample(sample_name)
    models = [FineStatics(FineModel(sample, FieldSpec(), FineSettings(ds_mm=ds, mass_scale=1.0))) for ds in ds_mm]
    zero = np.zeros(len(sample.beams))
    base = models[0].solve(zero)
    bases = refine(models, base, zero)
    for ds, b in zip(ds_mm, bases, strict=True):
        print(f"{sample_name} ds {ds} mm, 0 V: {np.round(b.node_z_mm, 5)} ({b.wall_s:.0f} s)", flush=True)
    entries: list[dict[str, object]] = [
        {"sample": sample_name, "ds_mm": ds, f"{what}_path_ds_mm": ds_mm[0], "dofs": m.fine.model.nv,
         "constraints": m.ne, "base_z_mm": b.node_z_mm.tolist(), "base": _case({}, b, None)}
        for ds, m, b in zip(ds_mm, models, bases, strict=True)]

    def solved(label: str, cur: F64, start: StaticResult) -> list[StaticResult]:
        rs = refine(models, models[0].stabilise(models[0].solve(cur, start=start)), cur)
        for ds, r, b in zip(ds_mm, rs, bases, strict=True):
            saddle = "" if r.saddle_z_mm is None else f", from the saddle {np.round(r.saddle_z_mm - b.node_z_mm, 5)}"
            print(f"{sample_name} ds {ds} mm, {label}: {np.round(r.node_z_mm - b.node_z_mm, 5)} "
                  f"({r.negative_eigenvalues} negative eigenvalues{saddle}, {r.descents} descents, "
                  f"{r.load_steps} load steps, "
                  f"{r.newton} Newton iterations, {r.wall_s:.0f} s)", flush=True)
        return rs

    def record(head: dict[str, object], rs: list[StaticResult]) -> list[dict[str, object]]:
        return [_case(head, r, (r.node_z_mm - b.node_z_mm).tolist(),
                      None if r.saddle_z_mm is None else (r.saddle_z_mm - b.node_z_mm).tolist())
                for r, b in zip(rs, bases, strict=True)]

    if what == "cases":
        from metatwin.core.network import build_network

        net = build_network(sample)
        per_ds: list[list[dict[str, object]]] = [[] for _ in ds_mm]
        for v in MESH_VOLTS_2X2:
            rs = solved(str(list(v)), net.current_matrix @ np.asarray(v, dtype=float), base)
            for listed, case in zip(per_ds, record({"volts": list(v)}, rs), strict=True):
                listed.append(case)
        for e, done_cases in zip(entries, per_ds, strict=True):
            e["cases"] = done_cases
    else:
        checks: list[list[dict[str, object]]] = [[] for _ in ds_mm]
        vias: dict[int, tuple[list[float], list[StaticResult]]] = {}
        directs: dict[tuple[float, ...], list[StaticResult]] = {}
        for target, index in MESH_PATHS:
            spec = PathSpec(sample_name, target, 0, index, 1)
            via_v, i_via, i_target, _ = spec.currents()
            if index not in vias:
                vias[index] = (via_v.tolist(), solved(f"random drive {index}", i_via, base))
            via_step = solved(f"{list(target)} from random drive {index}", i_target, vias[index][1][0])
            if target not in directs:
                directs[target] = solved(f"{list(target)}", i_target, base)
            head = {"target_volts": list(target), "via_seed": 0, "via_index": index, "via_volts": vias[index][0]}
            for check, at_via, at_step, at_direct in zip(checks, record({}, vias[index][1]), record({}, via_step),
                                                         record({}, directs[target]), strict=True):
                check.append({**head, "via": at_via, "via_step": at_step, "direct": at_direct})
        for e, done in zip(entries, checks, strict=True):
            e["paths"] = done
    return entries


def _case(head: dict[str, object], r: StaticResult, dz: object, saddle_dz: object = None) -> dict[str, object]:
    out = dict(head)
    if dz is not None:
        out["node_dz_mm"] = dz
    if saddle_dz is not None:
        out["saddle_dz_mm"] = saddle_dz
    out.update(converged=r.converged, residual_mn=r.residual_mn, negative_eigenvalues=r.negative_eigenvalues,
               descents=r.descents, load_steps=r.load_steps, newton=r.newton, wall_s=round(r.wall_s, 1))
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json
    from pathlib import Path

    p = argparse.ArgumentParser(prog="python -m validation.reference_static", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--what", choices=("beam", "mesh", "paths", "all"), default="all",
                   help="beam: one beam; mesh: the 2x2 under MESH_VOLTS_2X2; paths: the 2x2's load-path checks")
    p.add_argument("--ds", type=float, nargs="+", default=None,
                   help=f"rod edge lengths (mm), the first for the load paths, the others refined from it in "
                        f"turn (default: beam {' '.join(map(str, BEAM_DS_MM))}, "
                        f"mesh {' '.join(map(str, MESH_DS_MM))}, paths {' '.join(map(str, PATHS_DS_MM))})")
    p.add_argument("--append", action="store_true",
                   help="add to (or replace resolutions in) an existing --out file instead of starting anew")
    args = p.parse_args(argv)
    if args.ds is not None and not all(np.isfinite(d) and d > 0 for d in args.ds):
        p.error(f"--ds: expected positive edge lengths in mm, got {args.ds}")
    data: dict[str, list[dict[str, object]]] = {}
    if args.append and args.out.exists():
        data = json.loads(args.out.read_text())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    jobs: list[tuple[str, Callable[..., list[dict[str, object]]], tuple[object, ...]]] = []
    if args.what in ("beam", "all"):
        jobs.append(("single_beam", beam_cases, (tuple(args.ds or BEAM_DS_MM),)))
    for what, chain in (("mesh", MESH_DS_MM), ("paths", PATHS_DS_MM)):
        if args.what in (what, "all"):
            jobs.append(("mesh", mesh_cases, (tuple(args.ds or chain), "cases" if what == "mesh" else what)))
    for key, run, run_args in jobs:
        entries = {float(e["ds_mm"]): e for e in data.get(key, [])}  # type: ignore[arg-type]
        for new in run(*run_args):  # a resolution run again: its new parts replace the old ones
            ds = float(new["ds_mm"])  # type: ignore[arg-type]
            entries[ds] = {**entries.get(ds, {}), **new}
        data[key] = [entries[ds] for ds in sorted(entries, reverse=True)]
        args.out.write_text(json.dumps(data, indent=1))  # after every job: a long run keeps its parts
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
