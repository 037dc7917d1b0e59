"""The linear coupling model ``u = u0 + C (V - v0)``, its identification on a backend, and its file.

``C`` (K, P) is in mm of node displacement per port volt. The paper writes ``u = C V``; because
only potential differences drive currents, a voltage vector with all ports equal moves nothing,
so ``C @ 1 = 0`` on the physical device and the affine form around an operating point ``v0``
(default: every port at mid-range, which is flat, ``u0 = 0``) is the same model with the
operating point written out. Its rank is at most P - 1 for that reason.

Three identification methods, all measuring through the backend and an injected ``measure``:

- ``"lsq"`` (default): least squares ``u = a + C V`` on random feasible probes spread over the
  whole drive range. It averages the nonlinearity over the range that the targets use;
  ``n_probes`` >= P + 1.
- ``"sweep"``: the paper's characterisation (Fig. 1c, "linear regression on the FEA results" in
  the actuation range 0–4 V): each port alone is swept over ``sweep_points`` levels up to the top
  of the range (or of the current limit), the others at the bottom, and ``u = a + C V`` is fitted
  by least squares on those single-port drives (1 + P x sweep_points evaluations). A target that
  needs many ports at once drives the beams harder than any single-port sweep did, so on a sample
  that stiffens this model over-predicts there (the paper's 2x2).
- ``"central"``: central differences ``(u(v0 + h e_j) - u(v0 - h e_j)) / 2h`` around ``v0``
  (2P + 1 evaluations): the local tangent, exact for a linear plant.
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from metatwin.control.evaluate import MeasuredPlant
from metatwin.control.feasible import FeasibleSet
from metatwin.core.errors import ConfigError

METHODS = ("lsq", "sweep", "central")


@dataclass(frozen=True)
class LinearModel:
    """``u_mm = u0_mm + c_mm_per_v @ (V - v0_v)``; ``c_mm_per_v`` (K, P), ``v0_v`` (P,), ``u0_mm`` (K,)."""

    sample_name: str
    c_mm_per_v: NDArray[np.float64]
    v0_v: NDArray[np.float64]
    u0_mm: NDArray[np.float64]
    method: str = "given"
    n_evaluations: int = 0
    created: str = ""

    def __post_init__(self) -> None:
        k, p = self.c_mm_per_v.shape
        if self.v0_v.shape != (p,) or self.u0_mm.shape != (k,):
            raise ConfigError(
                f"coupling: C is {k}x{p}, so v0 must be ({p},) and u0 ({k},); "
                f"got {self.v0_v.shape} and {self.u0_mm.shape}"
            )

    @property
    def n_nodes(self) -> int:
        return int(self.c_mm_per_v.shape[0])

    @property
    def n_ports(self) -> int:
        return int(self.c_mm_per_v.shape[1])

    def predict_mm(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """(K,) predicted node displacements (mm) for port voltages (P,) (V)."""
        return np.asarray(self.u0_mm + self.c_mm_per_v @ (np.asarray(volts, dtype=float) - self.v0_v))

    @property
    def singular_values(self) -> NDArray[np.float64]:
        return np.asarray(np.linalg.svd(self.c_mm_per_v, compute_uv=False))

    def rank(self, rtol: float = 1e-3) -> int:
        """Numerical rank: singular values above ``rtol`` times the largest."""
        s = self.singular_values
        return int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0

    def condition(self, rtol: float = 1e-3) -> float:
        """Condition number on the range of C (largest over smallest retained singular value)."""
        s = self.singular_values
        r = self.rank(rtol)
        return float(s[0] / s[r - 1]) if r else float("inf")

    def describe(self) -> str:
        return (f"C {self.n_nodes}x{self.n_ports} ({self.method}, {self.n_evaluations} evaluations): "
                f"rank {self.rank()}, condition {self.condition():.3g}, "
                f"largest |C_ij| {np.max(np.abs(self.c_mm_per_v)):.3g} mm/V")


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def identify_central(plant: MeasuredPlant, feasible: FeasibleSet, sample_name: str, *,
                     v0: NDArray[np.float64] | None = None, step_v: float = 0.5) -> LinearModel:
    """C by central differences around ``v0`` (default mid-range), step ``step_v`` (V).

    Probes are projected into ``feasible``; each column divides by the voltage difference that was
    actually applied. Invalid nodes of either probe leave NaN in C, which is refused.
    """
    if not step_v > 0:
        raise ConfigError(f"model.step_v must be > 0, got {step_v!r}")
    centre = feasible.centre_v if v0 is None else feasible.project(np.asarray(v0, dtype=float))
    base = plant.evaluate(centre, kind="iterate")
    p = feasible.n_ports
    c = np.empty((base.dz_mm.size, p))
    for j in range(p):
        e = np.zeros(p)
        e[j] = step_v
        hi = plant.evaluate(centre + e, kind="probe")
        lo = plant.evaluate(centre - e, kind="probe")
        dv = hi.applied_v[j] - lo.applied_v[j]
        if abs(dv) < 1e-6:
            raise ConfigError(f"model.step_v: port {j} could not be moved within the limits")
        valid = hi.valid & lo.valid
        c[:, j] = np.where(valid, (hi.dz_mm - lo.dz_mm) / dv, np.nan)
    _refuse_nan(c)
    u0 = np.where(base.valid, base.dz_mm, 0.0)
    return LinearModel(sample_name, c, base.applied_v.copy(), u0, "central", plant.n_evaluations, _now())


def identify_lsq(plant: MeasuredPlant, feasible: FeasibleSet, sample_name: str, *,
                 rng: np.random.Generator, n_probes: int = 0) -> LinearModel:
    """C by least squares ``u = a + C V`` on ``n_probes`` random feasible probes (default 3P).

    Probes are uniform in the voltage box, projected onto the current limit. Each node is fitted on
    the probes where it was measured valid; too few valid probes are refused.
    """
    p = feasible.n_ports
    n = n_probes or 3 * p
    if n < p + 1:
        raise ConfigError(f"model.n_probes must be at least P + 1 = {p + 1}, got {n}")
    return _regress(plant, feasible, sample_name, lsq_probes(feasible, rng, n), "lsq")


def lsq_probes(feasible: FeasibleSet, rng: np.random.Generator, n: int) -> list[NDArray[np.float64]]:
    """``n`` random drives (P,) uniform in the voltage box (the plant projects each onto the
    current limit): the ``lsq`` identification's probes, and a parameter fit's
    (:mod:`metatwin.control.identify`)."""
    return [rng.uniform(feasible.lower_v, feasible.upper_v, feasible.n_ports) for _ in range(n)]


def identify_sweep(plant: MeasuredPlant, feasible: FeasibleSet, sample_name: str, *,
                   sweep_points: int = 4) -> LinearModel:
    """C by least squares ``u = a + C V`` on single-port sweeps: port j at ``sweep_points`` levels
    evenly spaced up to the upper bound (or the level at which a beam reaches the current limit,
    if lower), every other port at the lower bound, plus the all-lower state; the paper's Fig. 1c
    characterisation."""
    return _regress(plant, feasible, sample_name, sweep_probes(feasible, sweep_points), "sweep")


def sweep_probes(feasible: FeasibleSet, sweep_points: int = 4) -> list[NDArray[np.float64]]:
    """The ``sweep`` identification's drives (P,): the all-lower state, then each port alone at
    ``sweep_points`` levels up to the upper bound or the current limit."""
    if sweep_points < 1:
        raise ConfigError(f"model.sweep_points must be >= 1, got {sweep_points!r}")
    rest = np.full(feasible.n_ports, feasible.lower_v)
    probes = [rest]
    per_volt_ma = np.abs(feasible.current_matrix_ma_per_v).max(axis=0)  # (P,) largest beam current per V
    for j in range(feasible.n_ports):
        top = min(feasible.upper_v, feasible.lower_v + (1.0 - 1e-9) * feasible.max_current_ma / per_volt_ma[j])
        for level in np.linspace(feasible.lower_v, top, sweep_points + 1)[1:]:
            v = rest.copy()
            v[j] = level
            probes.append(v)
    return probes


def _regress(plant: MeasuredPlant, feasible: FeasibleSet, sample_name: str, probes: list[NDArray[np.float64]],
             method: str) -> LinearModel:
    """Measure ``probes`` (each projected onto ``feasible`` by the plant) and fit ``u = a + C V``
    per node on the probes where that node was valid."""
    p = feasible.n_ports
    volts, dz, valid = [], [], []
    for probe in probes:
        ev = plant.evaluate(probe, kind="probe")
        volts.append(ev.applied_v)
        dz.append(ev.dz_mm)
        valid.append(ev.valid)
    n = len(probes)
    v = np.array(volts)
    y = np.array(dz)
    ok = np.array(valid)
    design = np.hstack([np.ones((n, 1)), v])
    k = y.shape[1]
    c = np.empty((k, p))
    a = np.empty(k)
    for i in range(k):
        rows = ok[:, i]
        if rows.sum() < p + 1:
            raise ConfigError(f"model: node {i} was valid in only {rows.sum()} of {n} probes")
        coef, *_ = np.linalg.lstsq(design[rows], y[rows, i], rcond=None)
        a[i], c[i] = coef[0], coef[1:]
    v0 = feasible.centre_v
    return LinearModel(sample_name, c, v0, a + c @ v0, method, plant.n_evaluations, _now())


def identify(plant: MeasuredPlant, feasible: FeasibleSet, sample_name: str, method: str, *,
             rng: np.random.Generator, step_v: float = 0.5, n_probes: int = 0,
             sweep_points: int = 4) -> LinearModel:
    """Dispatch on ``method`` (one of :data:`METHODS`)."""
    if method == "lsq":
        return identify_lsq(plant, feasible, sample_name, rng=rng, n_probes=n_probes)
    if method == "sweep":
        return identify_sweep(plant, feasible, sample_name, sweep_points=sweep_points)
    if method == "central":
        return identify_central(plant, feasible, sample_name, step_v=step_v)
    raise ConfigError(f"model.method: unknown '{method}'; choose one of: {', '.join(METHODS)}")


def _refuse_nan(c: NDArray[np.float64]) -> None:
    bad = np.argwhere(~np.isfinite(c))
    if bad.size:
        raise ConfigError(f"model: node {bad[0][0]} was invalid while probing port {bad[0][1]}")


def save_model(model: LinearModel, path: str | Path) -> Path:
    """Write ``model`` as JSON (sample name, operating point, date, C) to ``path``."""
    out = Path(path)
    out.write_text(json.dumps({
        "sample": model.sample_name,
        "method": model.method,
        "created": model.created,
        "n_evaluations": model.n_evaluations,
        "rank": model.rank(),
        "condition": model.condition(),
        "v0_v": model.v0_v.tolist(),
        "u0_mm": model.u0_mm.tolist(),
        "c_mm_per_v": model.c_mm_per_v.tolist(),
    }, indent=1))
    return out


def load_model(path: str | Path, sample_name: str | None = None) -> LinearModel:
    """Read a model written by :func:`save_model`; check the sample name when given."""
    src = Path(path)
    try:
        raw = json.loads(src.read_text())
        model = LinearModel(
            str(raw["sample"]), np.asarray(raw["c_mm_per_v"], dtype=float),
            np.asarray(raw["v0_v"], dtype=float), np.asarray(raw["u0_mm"], dtype=float),
            str(raw.get("method", "given")), int(raw.get("n_evaluations", 0)), str(raw.get("created", "")),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{src}: not a coupling-model file ({type(exc).__name__}: {exc})") from None
    if sample_name is not None and model.sample_name != sample_name:
        raise ConfigError(f"{src}: coupling model is for sample '{model.sample_name}', not '{sample_name}'")
    return model

