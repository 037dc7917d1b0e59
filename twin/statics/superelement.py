"""Static condensation of the fine serpentine rods into two-node superelements.

Every beam segment is split at half its arc length; each half is a chain of frame elements along
the true serpentine centre line (edge ``ds_mm``), condensed exactly onto its two end points
(6 DOF each): ``K_c = K_bb - K_bi K_ii^-1 K_ib``, loads ``f_c = f_b + T^T f_i`` with the recovery
``u_i = T u_b + K_ii^-1 f_i``, ``T = -K_ii^-1 K_ib``. The condensation is exact for linear
elasticity, so the distributed moments of the serpentine legs (opposite Lorentz forces on
neighbouring legs) reach the nodes exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.geometry import beam_length_mm, resample, serpentine_centerline, to_sample_frame
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec, field_at
from metatwin.twin.actuation.lorentz import edge_forces_mn, vertex_forces_mn
from metatwin.twin.statics.frame import Section, chain_stiffness

#: standard gravity in mm/ms^2 (a mass in mg then weighs mg * G in mN)
GRAVITY_MM_MS2 = 9.81e-3


def section_of(sample: Sample) -> Section:
    pi = sample.pi
    e = pi.young_gpa * 1e6  # GPa -> kPa (mN/mm^2)
    return Section(e, e / (2 * (1 + pi.poisson)), pi.width_um * 1e-3, pi.thickness_um * 1e-3)


def segment_points(sample: Sample, beam_index: int, ds_mm: float) -> NDArray[np.float64]:
    """(n+1, 3) fine centre-line points of one beam segment in the sample frame (z = 0)."""
    beam = sample.beams[beam_index]
    line = serpentine_centerline(sample.serpentine, beam_length_mm(beam))
    xy = to_sample_frame(beam, resample(line, ds_mm))
    return np.c_[xy, np.zeros(len(xy))]


def line_mass_mg_per_mm(sample: Sample) -> float:
    pi, au = sample.pi, sample.au
    a_pi = pi.width_um * pi.thickness_um * 1e-6  # mm^2
    a_au = au.width_um * au.thickness_nm * 1e-9
    return pi.density_g_cm3 * a_pi + au.density_g_cm3 * a_au  # g/cm^3 = mg/mm^3


@dataclass(frozen=True)
class Half:
    """One condensed half-segment.

    ``k``: (12, 12) stiffness on [u_a, th_a, u_b, th_b] (sample frame); ``chord``: (3,) reference
    vector from a to b; ``load_per_ma``: (12,) condensed Lorentz load per mA of beam current;
    ``load_const``: (12,) condensed gravity (and added mass) load; ``recover``: (3(n-1), 12)
    interior translations per boundary displacement; ``recover_per_ma`` / ``recover_const``:
    interior translations due to interior loads; ``points``: (n+1, 3) reference fine points;
    ``mass``: (12, 12) condensed (Guyan) mass, mg.
    """

    beam: int
    k: NDArray[np.float64]
    chord: NDArray[np.float64]
    load_per_ma: NDArray[np.float64]
    load_const: NDArray[np.float64]
    recover: NDArray[np.float64]
    recover_per_ma: NDArray[np.float64]
    recover_const: NDArray[np.float64]
    points: NDArray[np.float64]
    mass: NDArray[np.float64]


@dataclass(frozen=True)
class Condensed:
    k: NDArray[np.float64]  # (12, 12)
    t: NDArray[np.float64]  # (6(n-1), 12) interior dofs per boundary dof
    k_ii_lu: tuple[NDArray[np.float64], NDArray[np.float64]]  # scipy lu_factor of K_ii


_CACHE: dict[tuple[object, ...], Condensed] = {}


def condensed_chain(sec: Section, points: NDArray[np.float64]) -> Condensed:
    """Stiffness condensation of a chain, cached by section and (rounded) shape."""
    from scipy.linalg import lu_factor

    rel = np.round(points - points[0], 9)
    key = (sec, rel.shape, rel.tobytes())
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    n = len(points) - 1
    k = chain_stiffness(sec, points)
    b = np.r_[0:6, 6 * n : 6 * n + 6]
    i = np.r_[6 : 6 * n]
    lu = lu_factor(k[np.ix_(i, i)])
    from scipy.linalg import lu_solve

    k_ib = k[np.ix_(i, b)]
    t = lu_solve(lu, -k_ib)
    kc = k[np.ix_(b, b)] + k_ib.T @ t
    out = Condensed(0.5 * (kc + kc.T), t, lu)
    if len(_CACHE) > 256:
        _CACHE.clear()
    _CACHE[key] = out
    return out


def condense(
    sec: Section,
    points: NDArray[np.float64],
    vertex_f_per_ma: NDArray[np.float64],
    vertex_f_const: NDArray[np.float64],
    vertex_mass: NDArray[np.float64],
    beam: int,
) -> Half:
    """Condense a chain (points (n+1, 3)) with vertex forces (n+1, 3) onto its two end points."""
    from scipy.linalg import lu_solve

    n = len(points) - 1
    cond = condensed_chain(sec, points)
    t = cond.t
    b = np.r_[0:6, 6 * n : 6 * n + 6]
    i = np.r_[6 : 6 * n]
    f_ma = _dof_forces(vertex_f_per_ma)
    f_c = _dof_forces(vertex_f_const)
    ui = lu_solve(cond.k_ii_lu, np.c_[f_ma[i], f_c[i]])
    load_ma = f_ma[b] + t.T @ f_ma[i]
    load_c = f_c[b] + t.T @ f_c[i]
    trans = np.array([6 * j + a for j in range(n - 1) for a in range(3)])  # interior translations
    # Guyan mass from lumped vertex masses (translations only)
    m_full = np.zeros(6 * (n + 1))
    for j in range(n + 1):
        m_full[6 * j : 6 * j + 3] = vertex_mass[j]
    phi = np.zeros((6 * (n + 1), 12))
    phi[b, np.arange(12)] = 1.0
    phi[i, :] = t
    mass = phi.T @ (m_full[:, None] * phi)
    return Half(beam, cond.k, points[-1] - points[0], load_ma, load_c, t[trans], ui[trans, 0], ui[trans, 1],
                points, mass)


def _dof_forces(vertex_f: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.zeros((len(vertex_f), 6))
    out[:, :3] = vertex_f
    return out.ravel()


def build_halves(
    sample: Sample,
    field: FieldSpec,
    ds_mm: float = 0.05,
    point_masses: tuple[tuple[int, float, float], ...] = (),
    gravity: bool = True,
) -> list[tuple[Half, Half]]:
    """Both condensed halves of every beam segment, in ``sample.beams`` order.

    ``point_masses``: (beam index, fraction of arc length 0..1, mass mg) hung on the beams.
    """
    sec = section_of(sample)
    lam = line_mass_mg_per_mm(sample)
    out = []
    for bi in range(len(sample.beams)):
        pts = segment_points(sample, bi, ds_mm)
        mid_b = field_at(field, 0.5 * (pts[1:] + pts[:-1]))
        f_ma = vertex_forces_mn(edge_forces_mn(pts, 1.0, mid_b))
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        vm = np.zeros(len(pts))
        vm[:-1] += 0.5 * lam * seg
        vm[1:] += 0.5 * lam * seg
        f_c = np.zeros_like(f_ma)
        if gravity:
            f_c[:, 2] -= vm * GRAVITY_MM_MS2
        cum = np.r_[0.0, np.cumsum(seg)]
        for beam, frac, mass in point_masses:
            if beam == bi:
                j = int(np.argmin(np.abs(cum - frac * cum[-1])))
                j = min(max(j, 1), len(pts) - 2)
                f_c[j, 2] -= mass * GRAVITY_MM_MS2
                vm[j] += mass
        m = len(pts) // 2
        a = condense(sec, pts[: m + 1], f_ma[: m + 1] * _ends(m, 1.0, 0.5), f_c[: m + 1] * _ends(m, 1.0, 0.5),
                     vm[: m + 1] * _ends(m, 1.0, 0.5)[:, 0], bi)
        n = len(pts) - 1
        b = condense(sec, pts[m:], f_ma[m:] * _ends(n - m, 0.5, 1.0), f_c[m:] * _ends(n - m, 0.5, 1.0),
                     vm[m:] * _ends(n - m, 0.5, 1.0)[:, 0], bi)
        out.append((a, b))
    return out


def _ends(n: int, first: float, last: float) -> NDArray[np.float64]:
    """(n+1, 1) weights sharing the split vertex between the two halves."""
    w = np.ones((n + 1, 1))
    w[0] = first
    w[-1] = last
    return w
