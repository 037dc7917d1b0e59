"""Linear 3D Euler-Bernoulli frame elements (mm-mg-ms units: force mN, stiffness mN/mm).

The serpentine's polyimide ribbon is a box section of width ``w`` (in plane) and thickness ``t``
(out of plane): A = w t, I_out = w t^3 / 12 (bending out of plane), I_in = t w^3 / 12 (in plane),
Saint-Venant J = w t^3 / 3 (1 - 0.63 t / w). Axial stiffness E A keeps the rod practically
inextensible, as MuJoCo's edge constraints do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Section:
    """Cross-section and material: E (kPa = mN/mm^2), G (kPa), lengths in mm."""

    young_kpa: float
    shear_kpa: float
    width_mm: float
    thickness_mm: float

    @property
    def area(self) -> float:
        return self.width_mm * self.thickness_mm

    @property
    def i_out(self) -> float:
        return self.width_mm * self.thickness_mm**3 / 12.0

    @property
    def i_in(self) -> float:
        return self.thickness_mm * self.width_mm**3 / 12.0

    @property
    def torsion_j(self) -> float:
        w, t = max(self.width_mm, self.thickness_mm), min(self.width_mm, self.thickness_mm)
        return w * t**3 / 3.0 * (1.0 - 0.63 * t / w)


def local_stiffness(sec: Section, length: float) -> NDArray[np.float64]:
    """12x12 stiffness in element axes (x along the element, z out of plane)."""
    e, g, a, lg = sec.young_kpa, sec.shear_kpa, sec.area, length
    iz, iy, j = sec.i_in, sec.i_out, sec.torsion_j  # iz: bending in the x-y plane (v), iy: w
    k = np.zeros((12, 12))
    ea = e * a / lg
    gj = g * j / lg
    k[0, 0] = k[6, 6] = ea
    k[0, 6] = k[6, 0] = -ea
    k[3, 3] = k[9, 9] = gj
    k[3, 9] = k[9, 3] = -gj
    # bending in x-y plane: dofs v1 (1), rz1 (5), v2 (7), rz2 (11)
    c = e * iz / lg**3
    idx = [1, 5, 7, 11]
    kb = c * np.array([
        [12, 6 * lg, -12, 6 * lg],
        [6 * lg, 4 * lg**2, -6 * lg, 2 * lg**2],
        [-12, -6 * lg, 12, -6 * lg],
        [6 * lg, 2 * lg**2, -6 * lg, 4 * lg**2],
    ])
    k[np.ix_(idx, idx)] += kb
    # bending in x-z plane: dofs w1 (2), ry1 (4), w2 (8), ry2 (10); ry = -dw/dx
    c = e * iy / lg**3
    idx = [2, 4, 8, 10]
    kb = c * np.array([
        [12, -6 * lg, -12, -6 * lg],
        [-6 * lg, 4 * lg**2, 6 * lg, 2 * lg**2],
        [-12, 6 * lg, 12, 6 * lg],
        [-6 * lg, 2 * lg**2, 6 * lg, 4 * lg**2],
    ])
    k[np.ix_(idx, idx)] += kb
    return k


def element_rotation(p0: NDArray[np.float64], p1: NDArray[np.float64]) -> NDArray[np.float64]:
    """3x3 matrix whose rows are the element axes (x along p0->p1, z = world z for in-plane p)."""
    ex = (p1 - p0) / np.linalg.norm(p1 - p0)
    ez = np.array([0.0, 0.0, 1.0])
    ey = np.cross(ez, ex)
    ey /= np.linalg.norm(ey)
    ez = np.cross(ex, ey)
    return np.stack([ex, ey, ez])


def chain_stiffness(sec: Section, points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Global 6(n+1) x 6(n+1) stiffness of a polyline of n frame elements (points (n+1, 3))."""
    n = len(points) - 1
    k = np.zeros((6 * (n + 1), 6 * (n + 1)))
    for i in range(n):
        r = element_rotation(points[i], points[i + 1])
        t = np.kron(np.eye(4), r)
        ke = t.T @ local_stiffness(sec, float(np.linalg.norm(points[i + 1] - points[i]))) @ t
        s = slice(6 * i, 6 * i + 12)
        k[s, s] += ke
    return k
