"""The fit: nonlinear least squares of the twin's node heights on the measured ones, with the twin
in the loop, and its report.

``scipy.optimize.least_squares`` (trust-region reflective, inside the keys' bounds, steps scaled
by the keys' resolutions) moves the fit units ``u`` (``ln p`` for log keys) to minimise
``sum ((s h_i(u) - y_i) / noise)^2`` over the fitted drives' valid nodes: ``h`` the twin's heights
(:class:`~metatwin.control.identify.predict.TwinChain`, the drives settled in the device's order),
``s`` the stereo scale (1 unless ``measurement.scale`` is fitted), ``y`` the measured heights. The
Jacobian is the twin's own sensitivities where it has them and finite differences elsewhere.

**The load path.** The optimiser's trials first follow the parameters: each drive settles from
its own state at the last trial (a few Newton steps, where the path from 0 V through the drives
may snap through on its way at every trial), in rounds of ``ROUND_EVALUATIONS``, each round's end
checked on the device's load path (every drive from the one before, from 0 V). Where the path's
heights differ from the followed ones by more than a tenth of the noise floor, the path reaches
other stable states of the serpentines than the followed ones, and from then on every trial
follows the path (slower, and a function of the parameters alone). The fit ends where a round
converged on heights the path confirms; ``optimizer.path_check_max_move_mm`` lists the checks.

**Stages.** Which stable state the load path reaches at a bifurcation it passes depends on the
parameters, so the objective has sheets, and a fit that starts far from the truth can settle on
one where the truth's states are not (on the 4x4 hidden truth: residual 21 um against the stereo's
10 um, the pose 1.2 mm off). Where there are at least ``3 STAGE_MIN_DRIVES`` fitted drives, the
fit therefore grows through prefixes of them (a third, two thirds, all): a walk that starts near
mid-range loads the sample little at first, where its states are unique, and each stage's point
puts the next stage's drives on the load path from there (``optimizer.stages``).

**Gauge.** Young's modulus multiplies every beam's stiffness, so with ``pi.young_gpa`` and every
beam's factor fitted only the products ``E s_b`` enter the shapes (exactly, but for the stubs of cut
beams): the fit then puts the beams' median factor to 1 (the sample's typical beam is intact, a
damaged one is the exception) and ``E`` takes the common factor; the median beam is the
reference, reported under ``gauge``, and the intervals are those of that gauge.

Afterwards (:func:`fit_twin`): the identifiability analysis (:mod:`metatwin.control.identify.analysis`),
and the prediction of the held-out drives by the fitted twin and by the twin the fit started from
(the nominal, or an earlier fit), as max |error| in fractions of L.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from metatwin.control.identify.analysis import analyse
from metatwin.control.identify.data import Drives
from metatwin.control.identify.fanout import Mapper
from metatwin.control.identify.keys import STIFFNESS_PREFIX, FitKey, TwinSetup, nominal_value, with_values
from metatwin.control.identify.predict import TwinChain
from metatwin.core.errors import ConfigError

__all__ = ["FitResult", "fit_twin"]

F64 = NDArray[np.float64]


#: a fit whose RMS residual falls below this fraction of the noise floor has nothing left to fit
#: (a twin measured by its truth): it stops there
EXACT_FRACTION = 1e-4
#: the end of a fit that followed the parameters is on the load path where the path's heights
#: differ from the followed ones by at most this fraction of the noise floor
PATH_FRACTION = 0.1
#: the trials of one round that follows the parameters, before its end is checked on the load path
ROUND_EVALUATIONS = 8
#: a fit of at least three times this many drives grows through prefixes of them (``_stages``)
STAGE_MIN_DRIVES = 8


class _Exact(Exception):
    """The residual is at the round-off floor of the twin's settles."""


@dataclass(frozen=True)
class FitResult:
    """``report`` (the JSON of ``metatwin identify --json``), ``setup`` the fitted twin and
    ``values`` every fitted key's value (identified or not: the point the fit ended at, which
    meets every fixed combination)."""

    report: dict[str, Any]
    setup: TwinSetup
    values: dict[str, float]
    identified: tuple[str, ...]
    #: the fit's built model and its setup: a later fit of the same twin starts from it
    donor: tuple[TwinSetup, Any] | None = None


def _stages(n_fit: int) -> list[int]:
    """The prefixes of the fitted drives the fit grows through: a third, two thirds, all, where
    there are at least ``3 * STAGE_MIN_DRIVES`` (else all at once)."""
    if n_fit < 3 * STAGE_MIN_DRIVES:
        return [n_fit]
    return [math.ceil(n_fit / 3), math.ceil(2 * n_fit / 3), n_fit]


def _gauge_keys(keys: Sequence[FitKey], setup: TwinSetup) -> list[int]:
    """Indices of the stiffness keys when Young's modulus and every intact beam's factor are fitted."""
    names = {k.key for k in keys}
    beams = [b.name for b in setup.sample.beams if b.name not in setup.perturbation.cut]
    if "pi.young_gpa" not in names or not all(f"{STIFFNESS_PREFIX}{b}" in names for b in beams):
        return []
    return [j for j, k in enumerate(keys) if k.kind == "stiffness"]


def _errors(pred: F64, drives: Drives, rows: NDArray[np.bool_], length_mm: float) -> tuple[float, float]:
    """Max |e| and RMS e (fractions of L) over the valid nodes of ``rows``."""
    ok = drives.valid[rows]
    e = (pred - drives.dz_mm[rows])[ok] / length_mm
    if e.size == 0:
        return math.nan, math.nan
    return float(np.max(np.abs(e))), float(np.sqrt(np.mean(e**2)))


def fit_twin(start: TwinSetup, keys: Sequence[FitKey], drives: Drives, *, noise_mm: float = 0.01,
             max_evaluations: int = 30, mapper: Mapper | None = None, progress: TextIO | None = sys.stderr,
             truth: dict[str, float] | None = None, donor: tuple[TwinSetup, Any] | None = None) -> FitResult:
    """Fit ``keys`` of the twin ``start`` to ``drives`` (see the module doc). ``donor``: a built
    model (and its setup) the fit's twin may start from (:class:`~metatwin.control.identify.predict.ParametricTwin`)."""
    if not noise_mm > 0:
        raise ConfigError(f"--noise-mm must be > 0, got {noise_mm!r}")
    if max_evaluations < 1:
        raise ConfigError(f"--max-evaluations must be >= 1, got {max_evaluations}")
    t0 = time.perf_counter()
    keys = list(keys)
    chain = TwinChain(start, drives, mapper, donor)
    n_fit, n_all = drives.n_fit, drives.n_drives
    fit_rows = ~drives.heldout
    held_rows = drives.heldout
    y = drives.dz_mm[:n_fit]
    ok = drives.valid[:n_fit]
    if ok.sum() <= len(keys):
        raise ConfigError(f"--fit: {len(keys)} parameters from {int(ok.sum())} measured heights; measure more drives "
                          "(--probes) or fit fewer parameters")
    length = start.sample.length_mm
    lo = np.array([k.to_fit(k.lower) for k in keys])
    hi = np.array([k.to_fit(k.upper) for k in keys])
    u0 = np.array([k.to_fit(nominal_value(start, k)) for k in keys])
    u0 = np.clip(u0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    res = np.array([k.resolution for k in keys])
    scale_j = next((j for j, k in enumerate(keys) if k.kind == "measurement"), None)

    def setup_at(u: F64) -> TwinSetup:
        return with_values(start, {k.key: k.from_fit(float(x)) for k, x in zip(keys, u, strict=True)})

    # the twin the fit starts from, on every drive (the held-out ones' nominal prediction)
    first = chain.predict(setup_at(u0), n_all) * start.scale
    nominal_held = _errors(first[n_fit:], drives, held_rows, length) if held_rows.any() else (math.nan, math.nan)
    nominal_fit = _errors(first[:n_fit], drives, fit_rows, length)
    state: dict[str, Any] = {"u": None, "pred": first[:n_fit], "n": 0, "m": n_fit}

    def heights(u: F64) -> F64:
        """The first ``state["m"]`` fitted drives' heights at ``u`` (the stage's prefix)."""
        m = state["m"]
        if state["u"] is None or not np.array_equal(u, state["u"]) or len(state["pred"]) != m:
            state["pred"] = chain.predict(setup_at(u), m, follow=state["follow"])
            state["u"] = u.copy()
        scale = setup_at(u).scale
        return np.asarray(state["pred"] * scale)

    f1 = drives.first_mode_hz
    f1_sigma = drives.first_mode_sigma_hz
    f1_start = chain.first_mode(setup_at(u0)) if f1 is not None else math.nan

    def residual(u: F64) -> F64:
        m = state["m"]
        r = ((heights(u) - y[:m]) / noise_mm)[ok[:m]]
        state["n"] += 1
        rms = float(np.sqrt(np.mean((r * noise_mm) ** 2)))
        if f1 is not None:  # the first mode, in units of its own uncertainty
            r = np.r_[r, (chain.first_mode(setup_at(u)) - f1) / f1_sigma]
        if progress is not None:
            print(f"[identify] evaluation {state['n']}: RMS residual {1e3 * rms:.3g} um "
                  f"({time.perf_counter() - t0:.1f} s)", file=progress, flush=True)
        if rms < EXACT_FRACTION * noise_mm:
            state["exact"] = u.copy()
            raise _Exact
        return r

    def jacobian(u: F64) -> F64:
        h = heights(u)
        jac = chain.jacobian(keys) * setup_at(u).scale
        if scale_j is not None:
            jac[:, :, scale_j] = h
        rows = jac[ok[: state["m"]]] / noise_mm
        if f1 is not None:
            rows = np.vstack([rows, chain.first_mode_gradient(setup_at(u), keys)[None, :] / f1_sigma])
        return np.asarray(rows)

    def solve(u_start: F64, budget: int) -> tuple[F64, dict[str, Any]]:
        n_before = state["n"]
        try:
            sol = least_squares(residual, u_start, jac=jacobian, bounds=(lo, hi), x_scale=res, method="trf",
                                ftol=1e-8, xtol=1e-8, gtol=1e-8, max_nfev=budget)
            return np.asarray(sol.x, dtype=float), {"status": int(sol.status), "message": str(sol.message)}
        except _Exact:
            return state["exact"], {"status": 5, "message": f"residual below {EXACT_FRACTION:g} of the noise floor"}
        finally:
            state["rounds"].append(state["n"] - n_before)

    # the trials follow the parameters (cheap small steps) in rounds, each checked on the device's
    # load path; once the path reaches other states than the followed ones, the trials follow the
    # path from then on (each a function of the parameters alone)
    state["rounds"] = []
    u = u0
    branch_moves: list[float] = []
    stages = _stages(n_fit)
    status: dict[str, Any] = {}
    for m in stages:
        # a stage: the first m drives, their states from the load path at the last stage's point
        state["m"], state["follow"], state["u"] = m, "parameters", None
        spent = state["n"]
        if m != stages[0]:
            chain.predict(setup_at(u), m, follow="path")
        while True:
            budget = max_evaluations - (state["n"] - spent)
            u, status = solve(u, budget if state["follow"] == "path" else min(budget, ROUND_EVALUATIONS))
            cont = heights(u)
            on_path = chain.predict(setup_at(u), n_all if m == n_fit else m, follow="path") * setup_at(u).scale
            state["u"] = None  # (the next trial goes on from the path's states)
            moved = float(np.max(np.abs(on_path[:m] - cont)[ok[:m]]))
            branch_moves.append(moved)
            if moved > PATH_FRACTION * noise_mm:
                state["follow"] = "path"
            converged = status["status"] != 0 and moved <= PATH_FRACTION * noise_mm
            if converged or max_evaluations - (state["n"] - spent) < 2:
                break
    status.update({"nfev": state["n"], "rounds": state["rounds"], "path_check_max_move_mm": branch_moves,
                   "trials_followed": state["follow"], "stages": stages})
    values = {k.key: k.from_fit(float(x)) for k, x in zip(keys, u, strict=True)}

    # the gauge of E and the beams' factors
    gauge: dict[str, Any] = {}
    gk = _gauge_keys(keys, start)
    analysed = list(range(len(keys)))
    if gk:
        logs = np.array([u[j] for j in gk])
        ref = gk[int(np.argmin(np.abs(logs - np.median(logs))))]
        shift = u[ref]
        young = next(j for j, k in enumerate(keys) if k.key == "pi.young_gpa")
        for j in gk:
            u[j] -= shift
        u[young] += shift
        values = {k.key: k.from_fit(float(x)) for k, x in zip(keys, u, strict=True)}
        gauge = {"reference": keys[ref].key, "value": 1.0,
                 "why": "pi.young_gpa and every beam's factor fitted: only their products enter the shapes; "
                        "the beams' median factor is 1"}
        analysed = [j for j in analysed if j != ref]
    fitted = setup_at(u)
    pred = chain.predict(fitted, n_fit, follow="parameters") * fitted.scale  # (the gauge moves no state)
    r_mm = (pred - y)[ok]
    jac = chain.jacobian(keys) * fitted.scale
    if scale_j is not None:
        jac[:, :, scale_j] = pred
    a_keys = [keys[j] for j in analysed]
    rows, resid = jac[ok][:, analysed], r_mm
    first_mode: dict[str, Any] = {}
    if f1 is not None:  # the first mode's row, weighted as a height of the noise floor's weight
        w = noise_mm / f1_sigma
        f_fit = chain.first_mode(fitted)
        rows = np.vstack([rows, w * chain.first_mode_gradient(fitted, keys)[None, analysed]])
        resid = np.r_[resid, w * (f_fit - f1)]
        first_mode = {"measured_hz": f1, "sigma_hz": f1_sigma, "fitted_hz": f_fit, "start_hz": f1_start}
    ana = analyse(rows, resid, a_keys, u[analysed], noise_mm)
    rms = float(np.sqrt(np.mean(r_mm**2)))
    held = _errors(on_path[n_fit:], drives, held_rows, length) if held_rows.any() else (math.nan, math.nan)

    params: dict[str, Any] = {}
    for key, ci_u, ident, uj in zip(a_keys, ana.ci95, ana.identified, u[analysed], strict=True):
        if not ident:
            continue
        v = key.from_fit(float(uj))
        lo_v, hi_v = key.from_fit(float(uj - ci_u)), key.from_fit(float(uj + ci_u))
        params[key.key] = {"value": v, "ci95": float(v * ci_u if key.scale == "log" else ci_u),
                           "interval": [lo_v, hi_v], "unit": key.unit,
                           "start": key.from_fit(float(u0[keys.index(key)]))}
    combos = {c.expression: {"value": c.value, "ci95": c.ci95, "exponents": c.exponents,
                             "ci95_is": "relative" if c.monomial else "absolute"} for c in ana.combinations}
    unidentified = {}
    for key, ci_u, ident, uj in zip(a_keys, ana.ci95, ana.identified, u[analysed], strict=True):
        if not ident:
            v = key.from_fit(float(uj))
            unidentified[key.key] = {"value": v, "unit": key.unit, "resolution": key.resolution,
                                     "ci95": float(v * ci_u if key.scale == "log" else ci_u)}
    notes = _notes(start, keys)
    report: dict[str, Any] = {
        "sample": start.sample.name, "model": start.sim.model, "source": drives.source,
        "fit": [k.key for k in keys], "params": params, "combinations": combos,
        "more_combinations": {"count": len(ana.many),
                              "keys": sorted({k for c in ana.many for k in c.exponents})},
        "unidentified": unidentified, "free": list(ana.free), "gauge": gauge,
        "fitted": values,
        "residual_rms_mm": rms, "sigma_mm": ana.sigma_mm, "noise_mm": noise_mm,
        "n_drives": n_fit, "n_heldout": int(held_rows.sum()), "n_residuals": int(ok.sum()),
        "heldout_max_abs_error": held[0], "heldout_rms_error": held[1],
        "nominal_heldout_max_abs_error": nominal_held[0], "nominal_heldout_rms_error": nominal_held[1],
        "nominal_fit_max_abs_error": nominal_fit[0],
        "evaluations": state["n"], "optimizer": status,
        "settles": chain.settles, "builds": chain.twin.builds, "wall_s": time.perf_counter() - t0,
        "notes": notes,
    }
    if first_mode:
        report["first_mode"] = first_mode
    if truth:
        report["truth"] = dict(truth)
    ident_keys = tuple(params)
    return FitResult(report, fitted, values, ident_keys, (chain.twin.base, chain.twin.base_model))


def _notes(start: TwinSetup, keys: Sequence[FitKey]) -> list[str]:
    out = []
    names = {k.key for k in keys}
    if start.field.model == "uniform" and names & {"field.dx_mm", "field.dy_mm"}:
        out.append("field.model = uniform: the field is the same everywhere, so dx and dy change nothing "
                   "(--set field.model=magnet makes the pose matter)")
    if start.field.model == "uniform" and {"field.dtheta_deg", "field.angle_deg"} <= names:
        out.append("field.model = uniform: only angle_deg - dtheta_deg enters the field")
    return out

