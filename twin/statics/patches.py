"""Rigid node patches (``sample.patch_mm`` > 0): where they cut the beams, their mass, their stiffness.

The ``3x3-optical`` sample carries a gold patch (``patch_mm`` square, ``au.thickness_nm`` of gold
on a polyimide pad of ``pi.thickness_um``) on every node. A patch is rigid over its square: the
beams attach at its edges, so along each beam's straight lead the first ``patch_mm / 2`` from the
node is part of the patch (the free serpentine of a segment shortens by ``patch_mm`` between two
patched nodes, by ``patch_mm / 2`` next to a port). The mechanics models build that as:

- **a rigid arm** per beam end at a patched node: the fine centre line from the node to the patch
  edge is one piece of its own (:func:`patch_cuts`), its section ``PATCH_STIFFNESS`` times as stiff
  as the ribbon's (:func:`patch_section`; the corotational energy is exact in rotation, so a stiff
  piece stays rigid at any tilt and costs nothing when it turns);
- **one rotation** for the node (the row and the column are bonded through the patch): the dof
  numbering shares the crossing's rotation at every patched node (``DofNumbering``);
- **its mass**, added on the ribbon's (the patch and the pad under it, less the ribbons the pad
  already holds), lumped so that the plate's inertia is exact: 1/3 on the node and 1/6 on each of
  the four arm ends at the patch edge (:func:`patch_vertex_masses_mg`). Mass, weight and first
  moments of a uniform square plate are then exact, and so are its moments of inertia about the
  node (m a^2 / 12 about each in-plane axis, m a^2 / 6 about the normal).

Pure numpy; lengths in mm, masses in mg.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from metatwin.core.samples import Sample
from metatwin.twin.statics.frame import Section

__all__ = [
    "PATCH_STIFFNESS",
    "arm_vertices",
    "patch_added_mass_mg",
    "patch_cuts",
    "patch_point_masses",
    "patch_section",
    "patch_vertex_masses_mg",
    "patched",
]

F64 = NDArray[np.float64]

#: how much stiffer than the ribbon's section a patch arm's is: rigid for the sample's loads (the
#: arms of 1e3 and 1e4 give node heights and patch tilts within 1e-4 of each other,
#: tests/test_optics_patches.py), well inside what the LDL' factorisations resolve
PATCH_STIFFNESS = 1.0e4


def patched(sample: Sample) -> bool:
    """Does the sample carry node patches?"""
    return sample.sample.patch_mm > 0.0 and sample.n_nodes > 0


def patch_section(sec: Section) -> Section:
    """The section of a rigid patch arm: the ribbon's, ``PATCH_STIFFNESS`` times as stiff."""
    return Section(sec.young_kpa * PATCH_STIFFNESS, sec.shear_kpa * PATCH_STIFFNESS, sec.width_mm, sec.thickness_mm)


def patch_added_mass_mg(sample: Sample) -> float:
    """The mass one patch adds to the ribbons at its node (mg): the gold over the whole square
    and the polyimide pad under it, less the ribbons' own polyimide inside the square (already in
    their line mass)."""
    a = sample.sample.patch_mm
    pi, au = sample.pi, sample.au
    w = pi.width_um * 1e-3
    arms = 2 if sample.sample.column_beams else 1  # strips of ribbon crossing the square
    ribbon_area = arms * a * w - (w * w if arms == 2 else 0.0)
    pad = pi.density_g_cm3 * pi.thickness_um * 1e-3 * max(a * a - ribbon_area, 0.0)
    gold = au.density_g_cm3 * au.thickness_nm * 1e-6 * a * a
    return pad + gold  # g/cm^3 = mg/mm^3


def _node_ends(sample: Sample, beam_index: int) -> tuple[bool, bool]:
    """Does segment ``beam_index`` start / end on a (patched) node (not a port)?"""
    beam = sample.beams[beam_index]
    nodes = set(sample.node_names)
    return beam.start in nodes, beam.end in nodes


def arm_vertices(sample: Sample, beam_index: int, cum_mm: F64) -> tuple[int, int]:
    """Fine-vertex indices of the patch edges on segment ``beam_index`` whose fine centre line has
    the arc lengths ``cum_mm`` (n+1,): ``(i_a, i_b)`` with vertices ``0..i_a`` on the start node's
    patch and ``i_b..n`` on the end node's (``i_a = 0`` / ``i_b = n`` where that end is a port or
    there are no patches). The arm runs along the segment's straight lead, whose arc length is its
    distance from the node."""
    n = len(cum_mm) - 1
    if not patched(sample):
        return 0, n
    half = 0.5 * sample.sample.patch_mm
    start, end = _node_ends(sample, beam_index)
    i_a = int(np.argmin(np.abs(cum_mm - half))) if start else 0
    i_b = int(np.argmin(np.abs(cum_mm - (cum_mm[-1] - half)))) if end else n
    if start and end and not 0 < i_a < i_b < n:
        raise ValueError(f"sample {sample.name}: patches of {sample.sample.patch_mm} mm leave no free beam on "
                         f"{sample.beams[beam_index].name}")
    return i_a, i_b


def patch_cuts(sample: Sample, beam_index: int, cum_mm: F64, piece_mm: float) -> tuple[NDArray[np.int64],
                                                                                     NDArray[np.bool_]]:
    """Vertex indices (m+1,) that cut segment ``beam_index`` into an even number m of pieces, and
    which pieces are rigid patch arms (m,).

    Without patches: ``metatwin.twin.statics.pieces.split_indices``'s cut (even, equal pieces).
    With them, every patch arm is a piece of its own and the free part between is cut into pieces
    of about ``piece_mm``, their count chosen so that m stays even: a cut beam opens at the middle
    junction (``DofNumbering.chain``), which then lies inside the free part, near its middle.
    """
    from metatwin.twin.statics.pieces import split_indices

    n = len(cum_mm) - 1
    if not patched(sample):
        cuts = split_indices(n, float(cum_mm[-1]), piece_mm)
        return cuts, np.zeros(len(cuts) - 1, dtype=bool)
    i_a, i_b = arm_vertices(sample, beam_index, cum_mm)
    arms = int(i_a > 0) + int(i_b < n)
    free_mm = float(cum_mm[i_b] - cum_mm[i_a])
    m_free = max(1, math.ceil(free_mm / piece_mm))
    if (m_free + arms) % 2:
        m_free += 1
    m_free = min(m_free, i_b - i_a)
    free = np.round(np.linspace(i_a, i_b, m_free + 1)).astype(np.int64)
    cuts = np.unique(np.r_[0, free, n])
    rigid = np.zeros(len(cuts) - 1, dtype=bool)
    if i_a > 0:
        rigid[0] = True
    if i_b < n:
        rigid[-1] = True
    return cuts, rigid


def patch_vertex_masses_mg(sample: Sample, beam_index: int, cum_mm: F64) -> F64:
    """(n+1,) the patch masses (mg) that segment ``beam_index`` carries on its fine vertices: at
    each patched node end, the node's share (1/3 of the patch, split among the beams meeting
    there) on the node vertex and 1/6 of the patch on the patch-edge vertex."""
    out = np.zeros(len(cum_mm))
    if not patched(sample):
        return out
    m = patch_added_mass_mg(sample)
    beam = sample.beams[beam_index]
    i_a, i_b = arm_vertices(sample, beam_index, cum_mm)
    for node, v_node, v_edge in ((beam.start, 0, i_a), (beam.end, len(cum_mm) - 1, i_b)):
        if node not in sample.node_names:
            continue
        n_arms = sum(1 for b in sample.beams if node in (b.start, b.end))
        out[v_edge] += m / 6.0
        out[v_node] += (m - n_arms * m / 6.0) / n_arms
    return out


def patch_point_masses(sample: Sample) -> tuple[tuple[str, float, float], ...]:
    """The patch masses as point masses (beam name, arc fraction, mg) at the patch edges, each
    patch shared equally by its beam ends, for a model whose nodes take no point mass of their own
    (the superelements: mass and weight exact, the plate's inertia about the node 3x too large)."""
    if not patched(sample):
        return ()
    from metatwin.core.geometry import beam_length_mm, serpentine_centerline

    arc_mm = [serpentine_centerline(sample.serpentine, beam_length_mm(b)).length_mm for b in sample.beams]
    m = patch_added_mass_mg(sample)
    half = 0.5 * sample.sample.patch_mm
    out: list[tuple[str, float, float]] = []
    for bi, beam in enumerate(sample.beams):
        n_arms_start = sum(1 for b in sample.beams if beam.start in (b.start, b.end))
        n_arms_end = sum(1 for b in sample.beams if beam.end in (b.start, b.end))
        start, end = _node_ends(sample, bi)
        if start:
            out.append((beam.name, half / float(arc_mm[bi]), m / n_arms_start))
        if end:
            out.append((beam.name, 1.0 - half / float(arc_mm[bi]), m / n_arms_end))
    return tuple(out)
