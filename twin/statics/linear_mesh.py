"""The small-load limit of a whole mesh by direct linear frame elements: an independent reference.

Every row and column is the fine reference's rod (``metatwin.twin.models.device.rod_pieces``: the same
serpentine centre line, one straight Euler-Bernoulli frame element per rod edge, box section of
the polyimide ribbon; ``metatwin.twin.statics.frame``), assembled as it stands, with no condensation and
none of the fast models' dof numbering: ports clamped (all six dofs of a rod's end vertex),
crossings tied in translation (``pin``, as the MuJoCo reference's ``connect``) or in translation
and rotation (``rigid``). The loads are the Lorentz forces ``I dl x B`` on the flat rods (and
gravity, optionally), lumped on the vertices as the MuJoCo reference applies them. ``K u = f``
then gives the node heights that any model of this device must approach as the currents go to
zero (``tests/test_twin_linear_mesh.py`` holds the superelements, the corotational model and
the MuJoCo rods to it).

Units: mm, mN, mA, T.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec, field_at
from metatwin.twin.actuation.lorentz import edge_forces_mn, vertex_forces_mn
from metatwin.twin.models.device import nodes_on_rods, rod_pieces
from metatwin.twin.statics.frame import chain_stiffness
from metatwin.twin.statics.superelement import GRAVITY_MM_MS2, line_mass_mg_per_mm, section_of


def linear_node_dz_mm(sample: Sample, beam_current_ma: NDArray[np.float64], field_spec: FieldSpec | None = None,
                      *, ds_mm: float = 0.1, node_joint: str = "pin", gravity: bool = False) -> NDArray[np.float64]:
    """Node heights (mm, ``sample.node_names`` order) of the linear mesh under the beam currents
    (mA, ``sample.beams`` order) in the field (default: ``FieldSpec()``) and, with ``gravity``,
    its weight."""
    field_spec = FieldSpec() if field_spec is None else field_spec
    rods, stiff, t, node_row = _assemble(sample, ds_mm, node_joint)
    n = stiff.shape[0]
    offset = np.cumsum([0] + [6 * len(r.points) for r in rods])
    force = np.zeros(n)
    cur = np.asarray(beam_current_ma, dtype=float)
    lam = line_mass_mg_per_mm(sample)
    for rod, o in zip(rods, offset, strict=False):
        pts = rod.points
        edge_beam = np.where(rod.beam[:-1] == rod.beam[1:], rod.beam[:-1], rod.beam[1:])
        f = vertex_forces_mn(edge_forces_mn(pts, cur[edge_beam], field_at(field_spec, 0.5 * (pts[1:] + pts[:-1]))))
        if gravity:
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            f[:-1, 2] -= 0.5 * lam * seg * GRAVITY_MM_MS2
            f[1:, 2] -= 0.5 * lam * seg * GRAVITY_MM_MS2
        idx = o + 6 * np.arange(len(pts))
        for a in range(3):
            force[idx + a] += f[:, a]
    u = t @ spla.spsolve((t.T @ stiff @ t).tocsc(), t.T @ force)
    return np.array([u[node_row[k] + 2] for k in range(len(sample.node_names))])


def _assemble(sample: Sample, ds_mm: float, node_joint: str) -> tuple[list[Any], sp.csr_matrix, sp.csr_matrix,
                                                                       dict[int, int]]:
    """The rods, the stiffness of all their vertex dofs (6 a vertex, rod after rod), the map ``T``
    from the free dofs to them (clamps and crossing ties applied) and each node's first dof."""
    if node_joint not in ("pin", "rigid"):
        raise ConfigError(f"node_joint must be 'pin' or 'rigid', got {node_joint!r}")
    rods = rod_pieces(sample, ds_mm)
    sec = section_of(sample)
    offset = np.cumsum([0] + [6 * len(r.points) for r in rods])
    n = int(offset[-1])
    rows, cols, vals = [], [], []
    for rod, o in zip(rods, offset, strict=False):
        k = chain_stiffness(sec, rod.points)
        i, j = np.nonzero(k)
        rows.append(i + o)
        cols.append(j + o)
        vals.append(k[i, j])
    stiff = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    # the column vertex of a crossing takes the row vertex's translation (and rotation: rigid)
    target = np.arange(n)
    start = {rod.name: int(o) for rod, o in zip(rods, offset, strict=False)}
    tied = 3 if node_joint == "pin" else 6
    node_row: dict[int, int] = {}
    for k_node, row_b, col_b in nodes_on_rods(sample, rods):
        rn, rj = row_b.rsplit("_", 1)
        row0 = start[rn] + 6 * int(rj)
        node_row[k_node] = row0
        if col_b is not None:
            cn, cj = col_b.rsplit("_", 1)
            col0 = start[cn] + 6 * int(cj)
            target[col0:col0 + tied] = np.arange(row0, row0 + tied)
    fixed = np.zeros(n, dtype=bool)
    for rod, o in zip(rods, offset, strict=False):
        m = len(rod.points)
        if rod.pinned_start:
            fixed[o:o + 6] = True
        if rod.pinned_end:
            fixed[o + 6 * (m - 1):o + 6 * m] = True
    free = np.unique(target[~fixed[target]])
    column = -np.ones(n, dtype=np.int64)
    column[free] = np.arange(len(free))
    keep = column[target] >= 0
    t = sp.csr_matrix((np.ones(int(keep.sum())), (np.flatnonzero(keep), column[target[keep]])),
                      shape=(n, len(free)))
    return rods, stiff, t, node_row


def linear_first_frequency_hz(sample: Sample, *, ds_mm: float = 0.1, node_joint: str = "pin") -> float:
    """The lowest natural frequency (Hz) of the flat mesh without loads: its stiffness with the
    rods' mass lumped on their vertices (half of each edge's to either end; translations only),
    ``K u = w^2 M u`` by shift-invert Lanczos: the reference for the fast models' masses."""
    rods, stiff, t, _ = _assemble(sample, ds_mm, node_joint)
    lam = line_mass_mg_per_mm(sample)
    mass = np.zeros(stiff.shape[0])
    offset = np.cumsum([0] + [6 * len(r.points) for r in rods])
    for rod, o in zip(rods, offset, strict=False):
        seg = np.linalg.norm(np.diff(rod.points, axis=0), axis=1)
        vm = np.r_[0.5 * seg, 0.0] + np.r_[0.0, 0.5 * seg]
        for a in range(3):
            mass[o + 6 * np.arange(len(rod.points)) + a] += lam * vm
    k_free = (t.T @ stiff @ t).tocsc()
    m_free = (t.T @ sp.diags(mass) @ t).tocsc()
    w2 = spla.eigsh(k_free, k=1, M=m_free, sigma=0.0, which="LM", return_eigenvectors=False)[0]
    return float(np.sqrt(max(float(w2), 0.0)) / (2 * np.pi) * 1e3)  # rad/ms -> Hz
