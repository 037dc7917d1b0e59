"""What the data fix: confidence intervals from the fit's Jacobian, and the combinations of the
parameters that the data fix where a parameter alone is not fixed.

At the optimum the residuals ``r = h(u) - y`` (mm) of ``m`` measured heights have the Jacobian
``J`` (m, p) in the fit units ``u`` (``ln p`` for log keys). With the noise variance ``s^2`` the
Fisher information is ``F = J'J / s^2`` and the parameters' covariance its inverse. ``s^2`` is
the residuals' own ``r'r / (m - p)`` (the unbiased estimate where the model fits), but never
below ``noise_mm^2``: a noise-free twin measured by its truth would otherwise call fixed what a
shift of a nanometre decides, which no bench can measure and which the twin's own discretisation
does not resolve either. Half-widths are Student-t 95% intervals with ``m - p`` degrees of freedom.

Each parameter has a resolution (:mod:`metatwin.control.identify.keys`); one whose half-width is
within it is **identified**. For the others, the information left on them once the identified
ones are accounted for is the Schur complement ``S = F_UU - F_UI F_II^-1 F_IU``; in units of
their resolutions its eigenvectors with a half-width within one unit are the **combinations**
the data fix. A combination of log keys is a monomial ``prod p_j^e_j`` (``e`` normalised to 1 on
its key of smallest exponent, and rounded to halves where the rounded one is fixed as well: the
scaling law's ``B / (E h^3)``; a key whose part in it is below ``PRUNE`` of the largest is left
out where the combination stays fixed without it); with a lin key among them it is the linear form
``sum e_j u_j``. A fixed combination of more than ``MAX_TERMS`` keys is counted, not spelt out
(where many parameters are unidentified, the fixed directions among them are many and mixed, and
no one of them says more than "these parameters together"). A parameter in
no fixed combination is **free**.

Eigenvalues below ``EIG_RTOL`` of the largest count as zero: an infinite variance along them
(as MuJoCo's ``sysid.calculate_intervals``), unless the parameter's component there is below
``V_ATOL``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.special
from numpy.typing import NDArray

from metatwin.control.identify.keys import FitKey

__all__ = ["Combination", "Identifiability", "analyse", "format_monomial"]

F64 = NDArray[np.float64]

EIG_RTOL = 1e-13
V_ATOL = 1e-9
#: a key whose part in a combination (in resolution units) is below this fraction of the largest
#: is left out of it where the combination stays fixed without it
PRUNE = 0.05
#: a fixed combination of more keys than this is counted in ``Identifiability.many``, not listed
MAX_TERMS = 4


@dataclass(frozen=True)
class Combination:
    """A fixed combination: ``exponents`` (key -> e), its ``value`` (the monomial, or the linear
    form where a lin key is in it), ``ci95`` (half-width: relative for a monomial, absolute for a
    linear form), ``monomial`` (all log keys) and its ``expression``."""

    exponents: dict[str, float]
    value: float
    ci95: float
    monomial: bool
    expression: str


@dataclass(frozen=True)
class Identifiability:
    """``sigma_mm`` the noise level used; ``ci95`` (p,) half-widths in fit units (inf where not
    fixed at all); ``identified`` (p,) bool; ``combinations``; ``free`` keys;
    ``many``: fixed combinations of more than ``MAX_TERMS`` keys (not spelt out in a report);
    ``covariance`` (p, p) in fit units (the pseudo-inverse of the information: finite along
    what the data fix)."""

    sigma_mm: float
    dof: int
    ci95: F64
    identified: NDArray[np.bool_]
    combinations: tuple[Combination, ...]
    free: tuple[str, ...]
    covariance: F64
    many: tuple[Combination, ...] = ()


def _variance(info: F64, a: F64) -> float:
    """``a' F^-1 a`` with zero eigenvalues of ``F`` as infinite variance along them."""
    lam, vec = np.linalg.eigh(0.5 * (info + info.T))
    top = max(float(lam.max(initial=0.0)), 1e-300)
    comp = vec.T @ a
    out = 0.0
    for li, ci in zip(lam, comp, strict=True):
        if abs(ci) <= V_ATOL * max(1.0, float(np.abs(a).max())):
            continue
        if li <= EIG_RTOL * top:
            return math.inf
        out += ci * ci / li
    return out


def format_monomial(exponents: dict[str, float]) -> str:
    """``{"field.tesla": 1, "pi.young_gpa": -1, "pi.thickness_um": -3}`` ->
    ``field.tesla / (pi.young_gpa * pi.thickness_um^3)``."""

    def term(key: str, e: float) -> str:
        e = abs(e)
        return key if abs(e - 1.0) < 1e-9 else f"{key}^{e:g}"

    num = [term(k, e) for k, e in exponents.items() if e > 0]
    den = [term(k, e) for k, e in exponents.items() if e < 0]
    top = " * ".join(num) if num else "1"
    if not den:
        return top
    return f"{top} / {den[0]}" if len(den) == 1 else f"{top} / ({' * '.join(den)})"


def _linear_form(exponents: dict[str, float], keys: dict[str, FitKey]) -> str:
    parts = []
    for k, e in exponents.items():
        name = f"ln({k})" if keys[k].scale == "log" else k
        parts.append(f"{e:+.3g} {name}")
    return " ".join(parts).lstrip("+")


def analyse(jac_mm: F64, residual_mm: F64, keys: Sequence[FitKey], u: F64, noise_mm: float) -> Identifiability:
    """The identifiability of ``keys`` at fit units ``u`` from the Jacobian ``jac_mm`` (m, p) and
    the residuals ``residual_mm`` (m,) (see the module doc)."""
    m, p = jac_mm.shape
    dof = max(m - p, 1)
    s2 = max(float(residual_mm @ residual_mm) / dof, noise_mm**2)
    info = jac_mm.T @ jac_mm / s2
    t = float(scipy.special.stdtrit(dof, 0.975))
    res = np.array([k.resolution for k in keys])
    ci = np.array([t * math.sqrt(_variance(info, np.eye(p)[j])) for j in range(p)])
    ident = ci <= res
    i_idx, u_idx = np.flatnonzero(ident), np.flatnonzero(~ident)
    cov = np.asarray(np.linalg.pinv(info, rcond=EIG_RTOL, hermitian=True), dtype=np.float64)
    combos: list[Combination] = []
    many: list[Combination] = []
    free: list[str] = []
    if u_idx.size:
        f_uu = info[np.ix_(u_idx, u_idx)]
        if i_idx.size:
            f_ui = info[np.ix_(u_idx, i_idx)]
            schur = f_uu - f_ui @ np.linalg.solve(info[np.ix_(i_idx, i_idx)], f_ui.T)
        else:
            schur = f_uu
        d = res[u_idx]
        scaled = d[:, None] * schur * d[None, :]
        mu, w = np.linalg.eigh(0.5 * (scaled + scaled.T))
        by_key = {k.key: k for k in keys}
        involved = np.zeros(u_idx.size, dtype=bool)
        for lam, vec in sorted(zip(mu, w.T, strict=True), key=lambda x: -x[0]):
            if lam <= 0 or t / math.sqrt(lam) > 1.0:
                continue
            coef = vec / d  # on the fit units u_U
            keep = np.abs(vec) > 1e-3 * np.abs(vec).max()
            e = np.where(keep, coef / coef[_lead(vec, coef)], 0.0)
            combo = _combination(e, u_idx, keys, by_key, u, schur, d, t)
            involved |= np.array([keys[int(j)].key in combo.exponents for j in u_idx])
            if len(combo.exponents) <= MAX_TERMS:
                combos.append(combo)
            else:  # a direction of many parameters at once: counted, not spelt out
                many.append(combo)
        free = [keys[int(j)].key for j, inv in zip(u_idx, involved, strict=True) if not inv]
    return Identifiability(math.sqrt(s2), dof, ci, ident, tuple(combos), tuple(free), cov, tuple(many))


def _lead(vec: F64, coef: F64) -> int:
    """The key a combination is normalised on: of the keys with a sizeable part in it (a tenth
    of the largest, in resolution units), the one of the smallest coefficient (so the others'
    exponents are whole multiples where the law has them: 1, -1, -3), the first in the fit's
    order of those within 10% of it."""
    big = np.flatnonzero(np.abs(vec) >= 0.1 * np.abs(vec).max())
    mags = np.abs(coef[big])
    return int(big[np.flatnonzero(mags <= mags.min() * 1.1)[0]])


def _combination(e: F64, u_idx: NDArray[np.int64], keys: Sequence[FitKey], by_key: dict[str, FitKey], u: F64,
                 schur: F64, d: F64, t: float) -> Combination:
    """The combination ``e' u_U`` (rounded to halves where the rounded one is fixed too)."""

    def ci_of(exps: F64) -> float:
        return t * math.sqrt(_variance(schur, exps))

    def fixed(exps: F64) -> bool:  # within one resolution unit, as the eigenvector is
        return bool(np.any(exps)) and ci_of(exps) <= float(np.linalg.norm(exps * d))

    use = e
    scaled = np.abs(e * d)
    pruned = np.where(scaled >= PRUNE * scaled.max(), e, 0.0)  # parts that hardly matter, left out
    if fixed(pruned):
        use = pruned
    rounded = np.round(2 * use) / 2
    if np.all(np.abs(rounded - use) < 0.05) and fixed(rounded):
        use = rounded
    ci = ci_of(use)
    names = [keys[int(j)].key for j in u_idx]
    exps = {n: float(x) for n, x in zip(names, use, strict=True) if x != 0}
    value_u = float(sum(x * u[int(j)] for j, x in zip(u_idx, use, strict=True)))
    monomial = all(by_key[n].scale == "log" for n in exps)
    if monomial:
        return Combination(exps, math.exp(value_u), ci, True, format_monomial(exps))
    return Combination(exps, value_u, ci, False, _linear_form(exps, by_key))
