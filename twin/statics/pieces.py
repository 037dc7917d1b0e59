"""Cut the fine serpentine of every beam segment into short condensed pieces (pure numpy).

Each segment's centre line (edge ``ds_mm``) is split into an even number of pieces of about
``piece_mm`` arc length (the middle junction is where a cut beam opens). Each piece is a chain of
Euler-Bernoulli frame elements condensed exactly onto its two end points
(``metatwin.twin.statics.superelement.condensed_chain``); what the corotational energy (``metatwin.twin.statics.corot``)
needs of its fine vertices is precomputed here as small tensors: the load moments of the dead
loads and the vector-area terms of the follower Lorentz load, and each piece's mass lumped onto
its two ends (for the time response, ``metatwin.twin.dynamics_corot``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec, field_at
from metatwin.twin.actuation.lorentz import MA_MM_T_TO_MN, edge_forces_mn, vertex_forces_mn
from metatwin.twin.statics.patches import patch_cuts, patch_section, patch_vertex_masses_mg
from metatwin.twin.statics.superelement import (
    GRAVITY_MM_MS2,
    Condensed,
    condensed_chain,
    line_mass_mg_per_mm,
    section_of,
    segment_points,
)

F64 = NDArray[np.float64]

#: default target arc length of one corotational piece (mm); see the README's convergence table
PIECE_MM = 0.7

#: the Levi-Civita symbol eps_ijk
LEVI_CIVITA = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    LEVI_CIVITA[_i, _j, _k], LEVI_CIVITA[_i, _k, _j] = 1.0, -1.0


@dataclass(frozen=True)
class Piece:
    """One condensed piece: fine vertices ``first..last`` (inclusive) of segment ``beam``."""

    beam: int
    first: int
    last: int
    k: F64  # (12, 12) on [u_a, th_a, u_b, th_b]
    points: F64  # (n+1, 3) reference positions, sample frame
    t: F64  # (n+1, 3, 12) vertex translation per end dof (linear recovery)
    u_ma: F64  # (n+1, 3) interior deflection per mA with the ends held
    u_c: F64  # (n+1, 3) interior deflection under gravity with the ends held
    f_ma: F64  # (n+1, 3) vertex Lorentz forces per mA (mN), field at the reference positions
    f_c: F64  # (n+1, 3) vertex gravity forces (mN)
    b_ma: F64  # (3,) mean field times 1e-3 (mN per mA mm)


@dataclass(frozen=True)
class Vertices:
    """All pieces' fine vertices stacked (V rows), for the vectorised recovery (``metatwin.twin.pose``)."""

    piece: NDArray[np.int64]  # (V,) piece of each vertex
    starts: NDArray[np.int64]  # (H,) first row of each piece
    rel: F64  # (V, 3) reference position relative to the piece's end a
    t: F64  # (V, 3, 9) translation per local deformation dof (th_a, u_b, th_b)
    u_ma: F64  # (V, 3) interior deflection per mA, ends held
    u_c: F64  # (V, 3) interior deflection under gravity, ends held


@dataclass(frozen=True)
class Pieces:
    """All pieces of a sample, stacked (H pieces) for the vectorised energy."""

    pieces: tuple[Piece, ...]
    beam_of: NDArray[np.int64]  # (H,)
    seg_points: tuple[F64, ...]  # per beam segment, its fine centre line (n+1, 3)
    const: dict[str, F64] = field(repr=False)  # k, chord, w0, q2, h1, h1p
    per_ma: dict[str, F64] = field(repr=False)  # f_tot, f_p, f_t, b per mA of the piece's beam
    fixed: dict[str, F64] = field(repr=False)  # f_tot, f_p, f_t, b of gravity (b = 0)
    vertices: Vertices = field(repr=False)
    #: (H, 2) each piece's mass (mg, point masses included) lumped onto its ends a and b, each
    #: vertex's split by where it lies along the chord (the total is kept exactly)
    end_mass_mg: F64 = field(repr=False)

    def data(self, beam_current_ma: F64) -> dict[str, F64]:
        """The energy's per-piece arrays under the given beam currents (mA, ``sample.beams`` order)."""
        i = np.asarray(beam_current_ma, dtype=float)[self.beam_of]
        out = dict(self.const)
        for key, per in self.per_ma.items():
            out[key] = per * i.reshape((-1,) + (1,) * (per.ndim - 1)) + self.fixed[key]
        return out


def split_indices(n_edges: int, arc_mm: float, piece_mm: float) -> NDArray[np.int64]:
    """Vertex indices (m+1,) that cut a polyline of ``n_edges`` edges into an even number m of pieces."""
    m = 2 * max(1, math.ceil(arc_mm / (2 * piece_mm)))
    m = min(m, 2 * (n_edges // 2))
    return np.round(np.linspace(0, n_edges, m + 1)).astype(np.int64)


def condense_piece(cond: Condensed, pts: F64, f_ma: F64, f_c: F64, b_ma: F64, beam: int, first: int) -> Piece:
    """One piece from its condensed chain and its vertex forces (per mA and fixed, mN)."""
    from scipy.linalg import lu_solve

    n = len(pts) - 1
    t = np.zeros((n + 1, 3, 12))
    t[0, :, 0:3] = np.eye(3)
    t[n, :, 6:9] = np.eye(3)
    u_ma = np.zeros((n + 1, 3))
    u_c = np.zeros((n + 1, 3))
    if n > 1:
        tt = cond.t.reshape(n - 1, 6, 12)
        t[1:n] = tt[:, 0:3, :]
        fi = np.zeros((n - 1, 6, 2))
        fi[:, 0:3, 0] = f_ma[1:n]
        fi[:, 0:3, 1] = f_c[1:n]
        ui = lu_solve(cond.k_ii_lu, fi.reshape(6 * (n - 1), 2)).reshape(n - 1, 6, 2)
        u_ma[1:n] = ui[:, 0:3, 0]
        u_c[1:n] = ui[:, 0:3, 1]
    return Piece(beam, first, first + n, cond.k, pts, t, u_ma, u_c, f_ma, f_c, b_ma)


def build_pieces(
    sample: Sample,
    field_spec: FieldSpec,
    ds_mm: float = 0.05,
    piece_mm: float = PIECE_MM,
    point_masses: tuple[tuple[int, float, float], ...] = (),
    gravity: bool = True,
) -> Pieces:
    """Pieces of every beam segment (``point_masses``: beam index, arc fraction 0..1, mass mg)."""
    sec = section_of(sample)
    lam = line_mass_mg_per_mm(sample)
    pieces: list[Piece] = []
    seg_pts: list[F64] = []
    end_mass: list[tuple[float, float]] = []
    for bi in range(len(sample.beams)):
        pts = segment_points(sample, bi, ds_mm)
        seg_pts.append(pts)
        b_edge = field_at(field_spec, 0.5 * (pts[1:] + pts[:-1]))
        dl = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.r_[0.0, np.cumsum(dl)]
        extra = np.zeros(len(pts))  # point masses on vertices (mg)
        for beam, frac, mass in point_masses:
            if beam == bi:
                j = int(np.argmin(np.abs(cum - frac * cum[-1])))
                extra[min(max(j, 1), len(pts) - 2)] += mass
        extra += patch_vertex_masses_mg(sample, bi, cum)  # rigid node patches, if any
        cuts, rigid = patch_cuts(sample, bi, cum, piece_mm)  # a patch arm is a rigid piece of its own
        for p, (i0, i1) in enumerate(itertools.pairwise(cuts)):
            pp = pts[i0 : i1 + 1]
            f_ma = vertex_forces_mn(edge_forces_mn(pp, 1.0, b_edge[i0:i1]))
            seg = dl[i0:i1]
            vm = np.zeros(len(pp))
            vm[:-1] += 0.5 * lam * seg
            vm[1:] += 0.5 * lam * seg
            w = np.ones(len(pp))  # a point mass on a junction vertex is shared by its two pieces
            if p > 0:
                w[0] = 0.5
            if p < len(cuts) - 2:
                w[-1] = 0.5
            vm += extra[i0 : i1 + 1] * w
            rel = pp - pp[0]
            frac_b = np.clip(rel @ rel[-1] / float(rel[-1] @ rel[-1]), 0.0, 1.0)  # along the chord
            end_mass.append((float(vm @ (1.0 - frac_b)), float(vm @ frac_b)))
            f_c = np.zeros_like(f_ma)
            if gravity:
                f_c[:, 2] = -vm * GRAVITY_MM_MS2
            b_ma = MA_MM_T_TO_MN * (seg[:, None] * b_edge[i0:i1]).sum(axis=0) / seg.sum()
            cond = condensed_chain(patch_section(sec) if rigid[p] else sec, pp)
            pieces.append(condense_piece(cond, pp, f_ma, f_c, b_ma, bi, int(i0)))
    return _stack(tuple(pieces), tuple(seg_pts), np.array(end_mass).reshape(-1, 2))


def _load_tensors(f: F64, rel: F64, t: F64) -> dict[str, F64]:
    return {"f_tot": f.sum(axis=0), "f_p": np.einsum("jk,jl->kl", f, rel), "f_t": np.einsum("jk,jlc->klc", f, t)}


def _stack(pieces: tuple[Piece, ...], seg_pts: tuple[F64, ...], end_mass_mg: F64) -> Pieces:
    const: dict[str, list[F64]] = {k: [] for k in ("k", "chord", "w0", "q2", "h1", "h1p")}
    per: dict[str, list[F64]] = {k: [] for k in ("f_tot", "f_p", "f_t", "b")}
    fix: dict[str, list[F64]] = {k: [] for k in ("f_tot", "f_p", "f_t", "b")}
    for pc in pieces:
        rel = pc.points - pc.points[0]
        t = pc.t.copy()
        t[:, :, 0:3] = 0.0  # the local deformation has no translation of end a
        const["k"].append(pc.k)
        const["chord"].append(rel[-1])
        const["w0"].append(np.einsum("jk,jl->kl", rel[:-1], rel[1:]))
        const["h1"].append(np.einsum("jmc,jl->mlc", t[:-1], rel[1:]))
        const["h1p"].append(np.einsum("jk,jmc->kmc", rel[:-1], t[1:]))
        const["q2"].append(np.einsum("rkl,jka,jlb->rab", LEVI_CIVITA, t[:-1], t[1:]))
        for dst, f, b in ((per, pc.f_ma, pc.b_ma), (fix, pc.f_c, np.zeros(3))):
            for key, val in _load_tensors(f, rel, t).items():
                dst[key].append(val)
            dst["b"].append(b)
    beam_of = np.array([pc.beam for pc in pieces], dtype=np.int64)
    sizes = [len(pc.points) for pc in pieces]
    verts = Vertices(
        np.repeat(np.arange(len(pieces)), sizes), np.r_[0, np.cumsum(sizes)[:-1]].astype(np.int64),
        np.vstack([pc.points - pc.points[0] for pc in pieces]),
        np.concatenate([pc.t[:, :, 3:] for pc in pieces]),
        np.vstack([pc.u_ma for pc in pieces]), np.vstack([pc.u_c for pc in pieces]),
    )
    return Pieces(
        pieces, beam_of, seg_pts,
        {k: np.stack(v) for k, v in const.items()},
        {k: np.stack(v) for k, v in per.items()},
        {k: np.stack(v) for k, v in fix.items()},
        verts, end_mass_mg,
    )
