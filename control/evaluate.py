"""One measured evaluation of the loss: project, apply, settle, capture, measure, score.

:class:`MeasuredPlant` is the only way the loops reach a backend. Every voltage vector goes
through :meth:`FeasibleSet.project` first, so nothing outside the bounds or above the current
limit is ever applied, whatever an optimiser proposes. It counts every evaluation, keeps a light
history (no images) and hands each evaluation with its frame to an injected ``sink`` (the rerun
log, a progress printer).

Errors are ``e_i = (u_i - u*_i) / L`` (fractions of the sample size L). The loss is
``f = sum of e_i**2 over the valid nodes``; invalid nodes are left out and counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from metatwin.control.feasible import FeasibleSet
from metatwin.control.measurement import Measure
from metatwin.core.backend import Backend, Frame
from metatwin.core.errors import DeviceError, LimitError


@dataclass(frozen=True)
class Evaluation:
    """One measured point. Arrays: volts (P,) in V, displacements (K,) in mm, errors (K,) in
    fractions of L (NaN where the node was invalid)."""

    index: int
    kind: str  # "iterate" (a point the controller chose) or "probe" (identification, Jacobian)
    requested_v: NDArray[np.float64]
    applied_v: NDArray[np.float64]
    dz_mm: NDArray[np.float64]
    valid: NDArray[np.bool_]
    errors: NDArray[np.float64]
    loss: float
    max_abs_error: float
    rms_error: float
    t_s: float
    truth_dz_mm: NDArray[np.float64] | None = None

    @property
    def n_invalid(self) -> int:
        return int(np.sum(~self.valid))


def score(dz_mm: NDArray[np.float64], valid: NDArray[np.bool_], target_mm: NDArray[np.float64],
          length_mm: float) -> tuple[NDArray[np.float64], float, float, float]:
    """Errors (K,) (NaN where invalid), loss, max |e| and RMS e over the valid nodes."""
    e = np.where(valid, (np.asarray(dz_mm) - target_mm) / length_mm, np.nan)
    ev = e[valid]
    if ev.size == 0:
        return e, float("nan"), float("nan"), float("nan")
    return e, float(np.sum(ev**2)), float(np.max(np.abs(ev))), float(np.sqrt(np.mean(ev**2)))


Sink = Callable[[str, Evaluation, Frame], None]


class ProbePoolLike(Protocol):
    """Evaluates groups of volts from a backend's snapshot (:class:`metatwin.control.probes.ProbePool`)."""

    def evaluate(self, state: Any, groups: Sequence[Sequence[NDArray[np.float64]]]) -> list[Any]: ...


class MeasuredPlant:
    """A backend seen through the feasible set, a measure callable and a target shape.

    ``target_mm`` (K,) target node displacements (mm), ``length_mm`` the L that normalises errors,
    ``name`` labels the evaluations for the sink (the controller name).
    """

    def __init__(self, backend: Backend, measure: Measure, feasible: FeasibleSet,
                 target_mm: NDArray[np.float64], length_mm: float, *, name: str = "",
                 sink: Sink | None = None, probes: ProbePoolLike | None = None) -> None:
        if backend.n_ports != feasible.n_ports:
            raise DeviceError(f"backend has {backend.n_ports} ports, the feasible set {feasible.n_ports}")
        self.backend = backend
        self.measure = measure
        self.feasible = feasible
        self.target_mm = np.asarray(target_mm, dtype=float)
        self.length_mm = float(length_mm)
        self.name = name
        self.sink = sink
        self.probes = probes
        self.history: list[Evaluation] = []
        self._t0 = time.perf_counter()

    @property
    def n_evaluations(self) -> int:
        return len(self.history)

    def evaluate(self, volts: NDArray[np.float64], kind: str = "iterate") -> Evaluation:
        """Project ``volts`` (P,) into the feasible set, apply, capture, measure and score."""
        requested = np.asarray(volts, dtype=float).reshape(-1)
        safe = self.feasible.project(requested)
        if not self.feasible.is_feasible(safe):  # the projection guarantees this; never send otherwise
            raise LimitError(f"{self.name}: projection failed to reach the feasible set; nothing applied")
        applied = np.asarray(self.backend.apply(safe), dtype=float)
        frame = self.backend.capture()
        reading = self.measure(frame)
        dz = np.asarray(reading.dz_mm, dtype=float)
        valid = np.asarray(reading.valid, dtype=bool) & np.isfinite(dz)
        if dz.shape != self.target_mm.shape:
            raise DeviceError(f"measure returned {dz.shape} displacements, expected {self.target_mm.shape}")
        if not valid.any():
            raise DeviceError(f"{self.name}: no node could be measured at evaluation {self.n_evaluations}")
        e, loss, emax, erms = score(dz, valid, self.target_mm, self.length_mm)
        truth = None if frame.truth_dz_mm is None else np.asarray(frame.truth_dz_mm, dtype=float)
        ev = Evaluation(self.n_evaluations, kind, requested, applied, dz, valid, e, loss, emax, erms,
                        time.perf_counter() - self._t0, truth)
        self.history.append(ev)
        if self.sink is not None:
            self.sink(self.name, ev, frame)
        return ev

    def evaluate_many(self, groups: Sequence[Sequence[NDArray[np.float64]]], kind: str = "probe") -> list[Evaluation]:
        """Evaluate groups of volts (P,) as :meth:`evaluate` does, in order. With a probe pool
        (``probes``, a twin plant), all of them in parallel from the current state (each group
        in one worker, its points one after the other, each from that state); the plant itself
        stays where it is. Without one, one after the other on the plant."""
        if self.probes is None:
            return [self.evaluate(v, kind) for g in groups for v in g]
        safe_groups = []
        for g in groups:
            safe = []
            for v in g:
                requested = np.asarray(v, dtype=float).reshape(-1)
                p = self.feasible.project(requested)
                if not self.feasible.is_feasible(p):
                    raise LimitError(f"{self.name}: projection failed to reach the feasible set; nothing applied")
                safe.append((requested, p))
            safe_groups.append(safe)
        results = self.probes.evaluate(self.backend.snapshot(),  # type: ignore[attr-defined]
                                       [[p for _, p in g] for g in safe_groups])
        out = []
        grey = np.full((8, 8, 3), 128, dtype=np.uint8)
        for g, res in zip(safe_groups, results, strict=True):
            for (requested, _), r in zip(g, res, strict=True):
                valid = r.valid & np.isfinite(r.dz_mm)
                if not valid.any():
                    raise DeviceError(f"{self.name}: no node could be measured at evaluation {self.n_evaluations}")
                e, loss, emax, erms = score(r.dz_mm, valid, self.target_mm, self.length_mm)
                ev = Evaluation(self.n_evaluations, kind, requested, r.applied_v, r.dz_mm, valid, e, loss, emax,
                                erms, time.perf_counter() - self._t0, r.truth_dz_mm)
                self.history.append(ev)
                out.append(ev)
                if self.sink is not None:  # a probe's images are never logged: a placeholder frame
                    t = time.monotonic()
                    self.sink(self.name, ev, Frame(grey, grey, r.applied_v, t, t, r.truth_mm, r.truth_dz_mm))
        return out

    def best(self, kind: str | None = "iterate") -> Evaluation:
        """The evaluation of lowest loss (among ``kind`` evaluations, or all when None)."""
        pool = [e for e in self.history if kind is None or e.kind == kind] or self.history
        if not pool:
            raise DeviceError(f"{self.name}: nothing has been evaluated yet")
        return min(pool, key=lambda e: e.loss)
