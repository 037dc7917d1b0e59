"""Lorentz forces on rod segments: F = I dl x B(x), in the mm-mg-ms unit system (force in mN).

With I in mA, dl in mm and B in T, ``I dl x B`` is in 1e-6 N = 1e-3 mN.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: factor from (mA * mm * T) to mN
MA_MM_T_TO_MN = 1e-3


def edge_forces_mn(
    points_mm: NDArray[np.float64], current_ma: float | NDArray[np.float64], b_tesla: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Force on each edge of a polyline (mN), ``(E, 3)`` for ``points_mm`` (E+1, 3).

    ``current_ma`` flows from the first point to the last (scalar or (E,)); ``b_tesla`` is the
    field at the edge midpoints, (E, 3) or (3,).
    """
    dl = np.diff(points_mm, axis=0)
    i = np.asarray(current_ma, dtype=float).reshape(-1, 1) if np.ndim(current_ma) else float(current_ma)
    return np.asarray(MA_MM_T_TO_MN * i * np.cross(dl, b_tesla))


def vertex_forces_mn(edge_f_mn: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lump edge forces (E, 3) onto the E+1 vertices, half to each end (mN)."""
    out = np.zeros((edge_f_mn.shape[0] + 1, 3))
    out[:-1] += 0.5 * edge_f_mn
    out[1:] += 0.5 * edge_f_mn
    return out
