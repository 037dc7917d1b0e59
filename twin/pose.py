"""Map the fast model's solution onto the MuJoCo rods (for rendering and ground truth)."""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import NDArray

from twin.models.device import DeviceLayout
from twin.statics.solver import Reduced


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


class RodPoser:
    """Writes rod vertex positions into ``data.qpos`` from a fast-model state."""

    def __init__(self, model: mujoco.MjModel, layout: DeviceLayout, red: Reduced):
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
        """Per rod, (n+1, 3) vertex translations interpolated from the half-segments' fine points."""
        halves = half_displacements(self.red, q, beam_current_ma)
        if self._gather is None:
            self._gather = self._gather_tables([len(h) for h in halves])
        allp = np.vstack(halves)
        return [(1 - w) * allp[i] + w * allp[i + 1] for i, w in self._gather]

    def _gather_tables(self, sizes: list[int]) -> list[tuple[NDArray[np.int64], NDArray[np.float64]]]:
        """Per rod, the row of each vertex's lower neighbour in the stacked half points, and its weight."""
        offs = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        out = []
        for rod in self._rods:
            rows, weights = [], []
            for bi, f in zip(rod.beam, rod.frac, strict=True):
                which, loc = (0, 2 * f) if f <= 0.5 else (1, 2 * f - 1)
                h = 2 * int(bi) + which
                x = loc * (sizes[h] - 1)
                i0 = min(int(np.floor(x)), sizes[h] - 2)
                rows.append(offs[h] + i0)
                weights.append(x - i0)
            out.append((np.array(rows, dtype=np.int64), np.array(weights)[:, None]))
        return out

    def write(self, data: mujoco.MjData, q: NDArray[np.float64], beam_current_ma: NDArray[np.float64]) -> None:
        for disp, adr, sel in zip(self.rod_displacements(q, beam_current_ma), self._qadr, self._sel, strict=True):
            data.qpos[adr] = disp[sel]
