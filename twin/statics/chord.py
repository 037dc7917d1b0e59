"""The chord-stretch law of a serpentine half-segment under out-of-plane deflection.

Why this exists: a serpentine that deflects out of plane must lengthen its chord. At small
stretch the legs unfold in plane and the chord is as stiff as the linear condensation says; beyond
a small stretch the legs twist and bend out of plane (a post-buckling mechanism, 455x softer since
(w/t)^2 = 455 for the ribbon), which a small-rotation superelement cannot represent. The fine,
geometrically exact MuJoCo rods (``validation.reference``) show it: one 1x8 beam at 27.5 mA rises ~4 mm,
a small-rotation model with the exact chord stretch only ~1 mm.

The law replaces the exact chord stretch ``s`` (mm) in the element's strain vector by ``phi(s)``,
chosen so that the axial energy ``k_a phi(s)^2 / 2`` equals ``k_a psi(s)`` with

    psi(s) = (1 - r) s_c^2 log cosh(s / s_c) + r s^2 / 2,      s_c = eps_c * l0,

i.e. the chord tension ``k_a (1 - r) s_c tanh(s / s_c) + k_a r s``: linear (the condensed chord
stiffness) for ``|s| << s_c``, then a plateau with the residual stiffness ratio ``r``. ``eps_c``
(a strain of the chord) and ``r`` are calibrated against the fine reference under the actual
Lorentz loads: a grid search of (eps_c, r) against ``validation/data/fine_reference.json`` (one 1x8
beam) gave eps_c = 0.0027, r = 0.001; the residuals, and why the law is off by default (non-unique
equilibria at high current; it does not carry over to the 2x2 mesh), are in the README. The
default ``eps_c = inf`` gives back the exact chord stretch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ChordLaw:
    """Softening chord law: strain scale ``eps_c`` (-, of the half-segment chord length) and
    post-buckling stiffness ratio ``r`` (0..1)."""

    eps_c: float = float("inf")
    r: float = 1.0

    def __post_init__(self) -> None:
        if not self.eps_c > 0:
            raise ValueError(f"sim.chord_eps must be > 0 (inf = exact chord), got {self.eps_c!r}")
        if not 0.0 <= self.r <= 1.0:
            raise ValueError(f"sim.chord_post_ratio must be in [0, 1], got {self.r!r}")

    @property
    def exact(self) -> bool:
        return bool(np.isinf(self.eps_c)) or self.r >= 1.0


def phi(law: ChordLaw, s: F64, l0: F64) -> tuple[F64, F64, F64]:
    """``phi(s)``, ``phi'(s)`` and ``phi''(s)`` elementwise (s, l0 in mm)."""
    if law.exact:
        return s, np.ones_like(s), np.zeros_like(s)
    sc = law.eps_c * l0
    r = law.r
    x = s / sc
    ax = np.abs(x)
    # log cosh(x) without overflow, and its series near 0
    logcosh = ax + np.log1p(np.exp(-2 * ax)) - np.log(2.0)
    small = ax < 1e-3
    logcosh = np.where(small, x * x / 2 - x**4 / 12, logcosh)
    psi = (1 - r) * sc * sc * logcosh + r * s * s / 2  # >= 0
    n = (1 - r) * sc * np.tanh(x) + r * s  # psi'
    dn = (1 - r) / np.cosh(np.minimum(ax, 300.0)) ** 2 + r  # psi''
    f = np.sign(s) * np.sqrt(2 * psi)
    safe = np.where(small, 1.0, f)
    d1 = np.where(small, 1 - (1 - r) * x * x / 4, n / safe)
    d2 = np.where(small, -(1 - r) * x / (2 * sc), (dn - d1 * d1) / safe)
    f = np.where(small, s * (1 - (1 - r) * x * x / 12), f)
    return f, d1, d2
