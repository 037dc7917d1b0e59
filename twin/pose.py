"""Map the fast model's solution onto the MuJoCo rods (for rendering and ground truth)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.twin.models.device import DeviceLayout
from metatwin.twin.statics.solver import Reduced

if TYPE_CHECKING:
    from metatwin.twin.statics.corot_solver import CorotModel


def half_displacements(red: Reduced, q: NDArray[np.float64], beam_current_ma: NDArray[np.float64]) -> list[
        NDArray[np.float64]]:
    """Per half-segment, (n+1, 3) translations of its fine points (boundary exact, interior by the
    linear recovery of the condensation)."""
    out = []
    for h, dof in zip(red.halves, red.dof, strict=True):
        qe = np.where(dof >= 0, q[np.maximum(dof, 0)], 0.0)
        inner = h.recover @ qe + beam_current_ma[h.beam] * h.recover_per_ma + h.recover_const
        out.append(np.vstack([qe[0:3], inner.reshape(-1, 3), qe[6:9]]))
    return out


def piece_displacements(red: CorotModel, q: NDArray[np.float64], beam_current_ma: NDArray[np.float64]) -> list[
        NDArray[np.float64]]:
    """Per corotational piece, (n+1, 3) translations of its fine vertices: the corotated linear
    recovery ``x_j = x_a + R_e (P_j + T_j d + u_j)``, ``u_j`` the interior deflection under the
    piece's own loads with its ends held (all pieces' vertices at once)."""
    from metatwin.twin.statics.corot import frames  # JAX, only for this model

    v = red.pieces.vertices
    qe = np.where(red.dof >= 0, q[np.maximum(red.dof, 0)], 0.0)
    rot, d = frames(qe, red.pieces.const["chord"])
    cur = np.asarray(beam_current_ma, dtype=float)[red.beam_of][v.piece]
    local = v.rel + np.einsum("vkc,vc->vk", v.t, d[v.piece, 3:]) + cur[:, None] * v.u_ma + v.u_c
    disp = qe[v.piece, 0:3] + np.einsum("vjk,vk->vj", rot[v.piece], local) - v.rel
    return np.split(disp, v.starts[1:])


def _spans(red: Reduced | CorotModel) -> list[tuple[int, int, int]]:
    """(beam, first, last fine vertex) of every half-segment or piece, in the stacked order."""
    if not isinstance(red, Reduced):  # a CorotModel (its module needs JAX: not imported here)
        return [(pc.beam, pc.first, pc.last) for pc in red.pieces.pieces]
    out: list[tuple[int, int, int]] = []
    for h in red.halves:
        n = len(h.points) - 1
        first = 0 if not out or out[-1][0] != h.beam else out[-1][2]
        out.append((h.beam, first, first + n))
    return out


class RodPoser:
    """Writes rod vertex positions into ``data.qpos`` from a fast-model state."""

    def __init__(self, model: mujoco.MjModel, layout: DeviceLayout, red: Reduced | CorotModel):
        self.red = red
        self._qadr: list[NDArray[np.int64]] = []
        self._sel: list[NDArray[np.int64]] = []
        self._rods = layout.rods
        self._gather: list[tuple[NDArray[np.int64], NDArray[np.float64]]] | None = None
        for rod in layout.rods:
            adr, sel = [], []
            for j in range(len(rod.points)):
                bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{rod.name}_{j}")
                if bid < 0 or model.body_jntnum[bid] != 3:
                    continue  # pinned point: part of the clamp
                jnt = model.body_jntadr[bid]
                adr.append(model.jnt_qposadr[jnt : jnt + 3])
                sel.append(j)
            self._qadr.append(np.array(adr, dtype=np.int64).reshape(-1, 3))
            self._sel.append(np.array(sel, dtype=np.int64))

    def rod_displacements(self, q: NDArray[np.float64], beam_current_ma: NDArray[np.float64]) -> list[
            NDArray[np.float64]]:
        """Per rod, (n+1, 3) vertex translations interpolated from the model's fine points."""
        if not isinstance(self.red, Reduced):
            parts = piece_displacements(self.red, q, beam_current_ma)
        else:
            parts = half_displacements(self.red, q, beam_current_ma)
        if self._gather is None:
            self._gather = self._gather_tables([len(p) for p in parts])
        allp = np.vstack(parts)
        return [(1 - w) * allp[i] + w * allp[i + 1] for i, w in self._gather]

    def _gather_tables(self, sizes: list[int]) -> list[tuple[NDArray[np.int64], NDArray[np.float64]]]:
        """Per rod, the row of each vertex's lower neighbour in the stacked fine points, and its weight."""
        offs = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        spans = _spans(self.red)
        by_beam: dict[int, list[int]] = {}
        for h, (beam, _, _) in enumerate(spans):
            by_beam.setdefault(beam, []).append(h)
        out = []
        for rod in self._rods:
            rows, weights = [], []
            for bi, f in zip(rod.beam, rod.frac, strict=True):
                mine = by_beam[int(bi)]
                x = float(f) * spans[mine[-1]][2]  # fine vertex coordinate along the segment
                h = next((k for k in mine if x <= spans[k][2]), mine[-1])
                loc = x - spans[h][1]
                i0 = min(int(np.floor(loc)), sizes[h] - 2)
                rows.append(offs[h] + i0)
                weights.append(loc - i0)
            out.append((np.array(rows, dtype=np.int64), np.array(weights)[:, None]))
        return out

    def write(self, data: mujoco.MjData, q: NDArray[np.float64], beam_current_ma: NDArray[np.float64]) -> None:
        for disp, adr, sel in zip(self.rod_displacements(q, beam_current_ma), self._qadr, self._sel, strict=True):
            data.qpos[adr] = disp[sel]
