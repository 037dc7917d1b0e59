"""The corotational twin's own parameter sensitivities: its equilibrium's derivative in a physical
parameter, by the implicit function theorem, and the same model at other parameter values without
a rebuild.

The corotational energy of every piece is ``1/2 d' K d + W(z; f_tot, f_p, f_t, b)``
(:mod:`metatwin.twin.statics.corot`): linear in the stiffness ``K`` and, jointly, in the load
tensors (the Lorentz tensors per mA times the beam current, plus gravity's). So where a parameter
enters only those tensors:

- the field strength ``B`` (uniform or the magnet pair, whose polarisation is scaled to the
  centre's ``tesla``): the Lorentz tensors scale with ``B``;
- Young's modulus ``E``: every piece's ``K`` scales with ``E`` (the shear modulus follows it);
- a beam's stiffness factor (:mod:`metatwin.twin.statics.stiffness`): that beam's pieces' ``K``;
- a point mass: gravity's tensors grow by those of the mass on its vertex;
- the field's direction or the sample's pose in the magnet: the Lorentz tensors are those of the
  field at the pieces' fine vertices (:func:`lorentz_per_ma`, the same computation as the build's);

the model at another value is the built one with those tensors replaced (:func:`with_tensors`:
no condensation, milliseconds), and the derivative of the equilibrium ``g(q, p) = 0`` is
``dq/dp = -H^-1 dg/dp``, with ``H`` the exact tangent at the equilibrium and ``dg/dp`` the energy
gradient of the tensors' derivative at fixed ``q`` (:func:`tensor_gradients`; exact for the linear
parameters, a central difference of the tensors for the field's geometry). No settle is repeated.

Units as the model's: mm, mN, mN mm; tensors per mA for the Lorentz ones, per mg for a mass.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import DeviceError
from metatwin.twin.actuation.field import FieldSpec, field_at
from metatwin.twin.actuation.lorentz import MA_MM_T_TO_MN
from metatwin.twin.statics import corot
from metatwin.twin.statics.corot_solver import Assembler, CorotModel, element_loads
from metatwin.twin.statics.superelement import GRAVITY_MM_MS2

__all__ = ["LOAD_KEYS", "EquilibriumTangent", "LorentzMap", "current_loads", "first_mode_hz", "lorentz_per_ma",
           "point_mass_fixed", "tensor_gradients", "with_tensors"]

F64 = NDArray[np.float64]

#: the per-piece tensors the energy is linear in (with ``k``)
LOAD_KEYS = ("f_tot", "f_p", "f_t", "b")


def _load_tensors(f: F64, rel: F64, t: F64) -> dict[str, F64]:
    return {"f_tot": f.sum(axis=0), "f_p": np.einsum("jk,jl->kl", f, rel), "f_t": np.einsum("jk,jlc->klc", f, t)}


def _piece_geometry(model: CorotModel) -> list[tuple[F64, F64]]:
    """Per piece: reference vertices relative to end a (n+1, 3) and the recovery without end a's
    translation (n+1, 3, 12), as the energy's tensors use them."""
    out = []
    for pc in model.pieces.pieces:
        t = pc.t.copy()
        t[:, :, 0:3] = 0.0
        out.append((pc.points - pc.points[0], t))
    return out


class LorentzMap:
    """The pieces' Lorentz tensors per mA of their beam's current (``f_tot``, ``f_p``, ``f_t``,
    ``b``: the model's ``pieces.per_ma``) in any field, for one model's pieces: the field at
    every fine edge's midpoint, its force ``I dl x B`` lumped half onto each end vertex, those
    forces' moments on the piece's reference vertices and recovery, and the piece's mean field, as
    the build computes them, all pieces at once (padded to the longest piece with edges of zero
    length, which carry nothing)."""

    def __init__(self, model: CorotModel) -> None:
        pcs = model.pieces.pieces
        n = max(len(pc.points) for pc in pcs)
        h = len(pcs)
        pts = np.empty((h, n, 3))
        t = np.zeros((h, n, 3, 12))
        for i, pc in enumerate(pcs):
            m = len(pc.points)
            pts[i, :m] = pc.points
            pts[i, m:] = pc.points[-1]
            t[i, :m] = pc.t
        t[:, :, :, 0:3] = 0.0
        self.rel = pts - pts[:, :1]
        self.t = t
        self.dl = np.diff(pts, axis=1)  # (H, n-1, 3)
        self.seg = np.linalg.norm(self.dl, axis=2)
        self.real = self.seg > 0
        self.mid = 0.5 * (pts[:, 1:] + pts[:, :-1])[self.real]

    def __call__(self, field: FieldSpec) -> dict[str, F64]:
        b = np.zeros(self.dl.shape)
        b[self.real] = field_at(field, self.mid)
        f_edge = MA_MM_T_TO_MN * np.cross(self.dl, b)
        f = np.zeros(self.rel.shape)
        f[:, :-1] += 0.5 * f_edge
        f[:, 1:] += 0.5 * f_edge
        return {"f_tot": f.sum(axis=1), "f_p": np.einsum("hjk,hjl->hkl", f, self.rel),
                "f_t": np.einsum("hjk,hjlc->hklc", f, self.t),
                "b": MA_MM_T_TO_MN * np.einsum("hj,hjk->hk", self.seg, b) / self.seg.sum(axis=1)[:, None]}


def lorentz_per_ma(model: CorotModel, field: FieldSpec) -> dict[str, F64]:
    """The pieces' Lorentz tensors per mA in ``field`` (:class:`LorentzMap`, made once)."""
    return LorentzMap(model)(field)


def point_mass_fixed(model: CorotModel, beam_index: int, at: float, gravity: bool = True) -> tuple[
        dict[str, F64], F64]:
    """Gravity's tensors (``f_tot``, ``f_p``, ``f_t``, ``b`` = 0) of 1 mg hung at arc fraction
    ``at`` of beam ``beam_index``, and its share of the pieces' end masses (H, 2) (mg per mg): the
    vertex nearest that arc length (not an end), shared half and half by two pieces where it is
    their junction, as the build places a point mass."""
    pcs = model.pieces
    pts = pcs.seg_points[beam_index]
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    j = int(np.argmin(np.abs(cum - at * cum[-1])))
    j = min(max(j, 1), len(pts) - 2)
    h = len(pcs.pieces)
    fixed = {"f_tot": np.zeros((h, 3)), "f_p": np.zeros((h, 3, 3)), "f_t": np.zeros((h, 3, 3, 12)),
             "b": np.zeros((h, 3))}
    end = np.zeros((h, 2))
    holders = [i for i, pc in enumerate(pcs.pieces) if pc.beam == beam_index and pc.first <= j <= pc.last]
    if not holders:
        raise DeviceError(f"point mass: no piece of beam {beam_index} holds vertex {j}")
    w = 1.0 / len(holders)
    for i in holders:
        pc = pcs.pieces[i]
        jl = j - pc.first
        rel = pc.points - pc.points[0]
        t = pc.t.copy()
        t[:, :, 0:3] = 0.0
        f = np.zeros_like(rel)
        if gravity:
            f[jl, 2] = -w * GRAVITY_MM_MS2
        for key, val in _load_tensors(f, rel, t).items():
            fixed[key][i] = val
        frac_b = float(np.clip(rel[jl] @ rel[-1] / float(rel[-1] @ rel[-1]), 0.0, 1.0))
        end[i] = (w * (1.0 - frac_b), w * frac_b)
    return fixed, end


def with_tensors(model: CorotModel, *, k: F64 | None = None, per_ma: Mapping[str, F64] | None = None,
                 fixed: Mapping[str, F64] | None = None, end_mass_mg: F64 | None = None) -> CorotModel:
    """``model`` with some of its per-piece tensors replaced: ``k`` (H, 12, 12), the Lorentz
    tensors per mA, gravity's, the pieces' end masses (H, 2). It shares the model's tangent
    pattern (the dofs are the same). The pieces' interior recovery for rendering is the built
    model's (a shape of the twin is rendered from a model built at its own values)."""
    pcs = model.pieces
    const = dict(pcs.const)
    if k is not None:
        const["k"] = np.asarray(k, dtype=float)
    new = dataclasses.replace(
        pcs, const=const,
        per_ma=dict(pcs.per_ma) if per_ma is None else {key: np.asarray(per_ma[key], dtype=float) for key in LOAD_KEYS},
        fixed=dict(pcs.fixed) if fixed is None else {key: np.asarray(fixed[key], dtype=float) for key in LOAD_KEYS},
        end_mass_mg=pcs.end_mass_mg if end_mass_mg is None else np.asarray(end_mass_mg, dtype=float))
    return dataclasses.replace(model, pieces=new, tangent=model.tangent)


def _gather(model: CorotModel, q: F64) -> F64:
    return np.where(model.dof >= 0, np.asarray(q, dtype=float)[np.maximum(model.dof, 0)], 0.0)


def _assemble(model: CorotModel, per_piece: F64) -> F64:
    ok = model.dof >= 0
    return np.bincount(model.dof[ok], weights=per_piece[ok], minlength=model.n_dof).astype(np.float64)


def tensor_gradients(model: CorotModel, q: F64, *, k: F64 | None = None, loads: Mapping[str, F64] | None = None,
                     groups: Sequence[NDArray[np.bool_]] | None = None) -> F64:
    """The energy gradient (n_dof,) at ``q`` of the pieces with stiffness ``k`` (H, 12, 12) and
    load tensors ``loads`` (each absent one zero) in place of their own: since the energy is
    linear in them, with ``k = dK/dp`` and ``loads = dW/dp`` it is ``dg/dp`` at fixed ``q``.
    ``groups``: piece masks (H,) whose gradients are summed apart, one column each (n_dof, G):
    one beam's stiffness each from one evaluation."""
    pcs = model.pieces
    h = len(pcs.pieces)
    data = {key: pcs.const[key] for key in pcs.const}
    data["k"] = np.zeros((h, 12, 12)) if k is None else np.asarray(k, dtype=float)
    for key in LOAD_KEYS:
        data[key] = np.zeros_like(pcs.per_ma[key]) if loads is None or key not in loads else np.asarray(
            loads[key], dtype=float)
    per = corot.gradients(_gather(model, q), data)
    if groups is None:
        return _assemble(model, per)
    return np.column_stack([_assemble(model, per * np.asarray(g, dtype=float)[:, None]) for g in groups])


def current_loads(model: CorotModel, per_ma: Mapping[str, F64], beam_current_ma: F64) -> dict[str, F64]:
    """Lorentz tensors per mA (H, ...) times each piece's beam current (mA)."""
    i = np.asarray(beam_current_ma, dtype=float)[model.pieces.beam_of]
    return {key: np.asarray(per_ma[key]) * i.reshape((-1,) + (1,) * (np.ndim(per_ma[key]) - 1)) for key in LOAD_KEYS}


class EquilibriumTangent:
    """The exact tangent ``H`` of ``model`` at its equilibrium ``q`` under ``beam_current_ma``,
    factorised once: :meth:`sensitivity` turns ``dg/dp`` columns into ``dq/dp = -H^-1 dg/dp``.
    The implicit function theorem needs ``H`` regular, not positive definite (``negative``
    counts its negative eigenvalues: a settled state next to a neutral one can show a few tiny
    ones); a singular tangent is refused (the state's derivative is not defined there)."""

    def __init__(self, model: CorotModel, q: F64, beam_current_ma: F64) -> None:
        asm = Assembler(model, element_loads(model, np.asarray(beam_current_ma, dtype=float)))
        _, self.residual, hmat = asm.terms(np.asarray(q, dtype=float))
        lu = asm.factor(hmat)
        if lu is None:
            raise DeviceError("sensitivity: the tangent at the state is singular")
        self._lu = lu
        self.negative = lu.negative_count()
        self.smallest_pivot = float(np.min(np.abs(lu.pivots)))

    def sensitivity(self, dg_dp: F64) -> F64:
        """``-H^-1 dg/dp`` for columns (n_dof,) or (n_dof, m)."""
        rhs = np.asarray(dg_dp, dtype=float)
        if rhs.ndim == 1:
            return -self._lu.solve(rhs)
        return np.column_stack([-self._lu.solve(rhs[:, j]) for j in range(rhs.shape[1])])

    def rows(self, dofs: NDArray[np.int64], dg_dp: F64) -> F64:
        """``(-H^-1 dg/dp)[dofs]`` (len(dofs), m): by the adjoint (H is symmetric: one solve per
        dof asked for) where there are more columns than dofs, else by the columns."""
        rhs = np.asarray(dg_dp, dtype=float).reshape(len(self.residual), -1)
        dofs = np.asarray(dofs, dtype=np.int64)
        if rhs.shape[1] <= len(dofs):
            return self.sensitivity(rhs)[dofs]
        unit = np.zeros(len(self.residual))
        adj = np.empty((len(dofs), len(self.residual)))
        for k, d in enumerate(dofs):
            unit[d] = 1.0
            adj[k] = self._lu.solve(unit)
            unit[d] = 0.0
        return -adj @ rhs


def first_mode_hz(model: CorotModel, q: F64, beam_current_ma: F64 | None = None) -> float:
    """The lowest natural frequency (Hz) of ``model`` about its equilibrium ``q`` (under
    ``beam_current_ma``, default none: the 0 V state), with the pieces' lumped mass: the first
    mode the time response rings at (:func:`metatwin.twin.dynamics_corot.first_frequency_hz`).
    Its dependence on the parameters differs from the statics': ~ h sqrt(E / rho) against the
    shapes' B / (E h^3)."""
    from metatwin.twin.dynamics_corot import first_frequency_hz, lumped_mass_mg

    current = np.zeros(len(model.sample.beams)) if beam_current_ma is None else np.asarray(beam_current_ma)
    asm = Assembler(model, element_loads(model, current))
    _, _, k0 = asm.terms(np.asarray(q, dtype=float))
    return first_frequency_hz(asm, k0, lumped_mass_mg(model))
