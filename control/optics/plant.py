"""One evaluation of the optical loss on a plant: project, apply, read the spots, read u5, score.

:class:`OpticalPlant` is how the optical loops reach a backend (twin, HIL or rig). Every voltage
vector goes through :meth:`~metatwin.control.feasible.FeasibleSet.project` first. Two readers
turn the device's state into the loss's inputs:

- the spots (:class:`CameraSpots`: the top camera's image, the spots found per colour
  (:mod:`metatwin.control.optics.spots`) and mapped onto the screen plane
  (:class:`~metatwin.control.optics.screen.ScreenMap`); or :class:`TruthSpots`: the twin's traced
  beams);
- the held node's displacement u5 (:class:`VisionU5`: the stereo pair; :class:`ModelU5`: the
  linear model's prediction, the paper's way; :class:`TruthU5`: the twin's).

A point the loop chose (``kind = "iterate"``) reads both; a finite-difference probe reads only
the spots (the loss's gradient takes u5's part from the linear model), which saves the stereo
capture. An evaluation whose spot is missing (off the screen, or off its patch) is scored with
``MISSING_PENALTY_MM`` in place of the distance, so a loop turns back from it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from metatwin.control.feasible import FeasibleSet
from metatwin.control.optics.config import OpticsConfig
from metatwin.control.optics.loss import LossTerms, loss_terms
from metatwin.control.optics.screen import ScreenMap
from metatwin.control.optics.spots import Spot, detect_spots
from metatwin.core.backend import Backend, Frame
from metatwin.core.errors import DeviceError, LimitError
from metatwin.core.optics import ScreenFrame

__all__ = [
    "MISSING_PENALTY_MM",
    "CameraSpots",
    "ModelU5",
    "OpticalEvaluation",
    "OpticalPlant",
    "SpotReading",
    "TruthSpots",
    "TruthU5",
    "VisionU5",
]

F64 = NDArray[np.float64]
#: the spot distance (mm) an evaluation with a missing spot is scored with
MISSING_PENALTY_MM = 100.0


@dataclass(frozen=True)
class SpotReading:
    """The two spots on the screen plane ``spots_mm`` (2, 2) (mm; NaN where missing), which were
    ``found`` (2,), why not (``reasons``), and where the camera saw them: the ``image`` and the
    pixels (2, 2) (None for ground truth); on the twin the true spots (2, 2) mm and statuses, and
    (traced) how far each beam's footprint stays inside its patch (2,) mm."""

    spots_mm: F64
    found: NDArray[np.bool_]
    reasons: tuple[str, ...]
    image: NDArray[np.uint8] | None = None
    spots_px: F64 | None = None
    truth_mm: F64 | None = None
    truth_status: tuple[str, ...] = ()
    truth_margin_mm: F64 | None = None

    @property
    def delta_mm(self) -> F64:
        """(2,) spot 1 - spot 2 (mm; NaN unless both were found)."""
        return np.asarray(self.spots_mm[0] - self.spots_mm[1])


class SpotReader(Protocol):
    def read(self) -> SpotReading: ...


class CameraSpots:
    """The spots as the top camera sees them: ``capture()`` gives a
    :class:`~metatwin.core.optics.ScreenFrame`, the spots of ``colors`` are found in it (inside
    ``roi``, the screen's pixels) and mapped onto the screen plane by ``screen``."""

    def __init__(self, capture: Callable[[], ScreenFrame], screen: ScreenMap, colors: tuple[str, ...],
                 roi: NDArray[np.bool_] | None = None) -> None:
        self.capture = capture
        self.screen = screen
        self.colors = colors
        self.roi = roi

    def read(self) -> SpotReading:
        frame = self.capture()
        spots: list[Spot] = detect_spots(frame.image, self.colors, self.roi)
        px = np.array([s.centre_px for s in spots])
        mm = self.screen.to_mm(px)
        return SpotReading(mm, np.array([s.found for s in spots]), tuple(s.reason for s in spots), frame.image,
                           px, frame.truth_spots_mm, frame.truth_status)


class TruthSpots:
    """The spots where the twin's traced beams land (:class:`~metatwin.twin.optics.TwinOptics`)."""

    def __init__(self, optics: Any) -> None:
        self.optics = optics

    def read(self) -> SpotReading:
        traces = self.optics.trace()
        mm = np.array([t.spot_mm if t.ok else np.full(2, np.nan) for t in traces])
        status = tuple(t.status for t in traces)
        return SpotReading(mm, np.array([t.ok for t in traces]), tuple("" if t.ok else t.status for t in traces),
                           truth_mm=mm.copy(), truth_status=status,
                           truth_margin_mm=np.array([t.edge_margin_mm for t in traces]))


class U5Reader(Protocol):
    def read(self, applied_v: F64) -> tuple[float, Frame | None]: ...


class VisionU5:
    """u5 from the stereo pair: ``backend.capture()`` measured by ``measure`` (node ``node``).
    Where the node comes back invalid (a ghost match, docs/vision.md "Known limits"), up to
    ``tries`` frames are taken; NaN when none measures it."""

    def __init__(self, backend: Backend, measure: Callable[[Frame], Any], node: int, tries: int = 3) -> None:
        self.backend, self.measure, self.node, self.tries = backend, measure, node, max(1, tries)

    def read(self, applied_v: F64) -> tuple[float, Frame | None]:
        frame: Frame | None = None
        for _ in range(self.tries):
            frame = self.backend.capture()
            reading = self.measure(frame)
            if bool(np.asarray(reading.valid)[self.node]):
                return float(np.asarray(reading.dz_mm)[self.node]), frame
        return float("nan"), frame


class ModelU5:
    """u5 as the linear model predicts it for the applied volts (the paper's way)."""

    def __init__(self, model: Any, node: int) -> None:
        self.model, self.node = model, node

    def read(self, applied_v: F64) -> tuple[float, Frame | None]:
        return float(self.model.predict_mm(applied_v)[self.node]), None


class TruthU5:
    """u5 of the twin (its true node displacement)."""

    def __init__(self, twin: Any, node: int) -> None:
        self.twin, self.node = twin, node

    def read(self, applied_v: F64) -> tuple[float, Frame | None]:
        return float(self.twin.node_dz_mm()[self.node]), None


@dataclass(frozen=True)
class OpticalEvaluation:
    """One point: volts (P,) V, the spots (:class:`SpotReading`), u5 (mm; NaN for a probe or where
    it could not be measured), the loss's terms and total (NaN for a probe), and on the twin the
    truth: u5 and the spots' true distance (mm)."""

    index: int
    kind: str
    requested_v: F64
    applied_v: F64
    spots: SpotReading
    u5_mm: float
    terms: LossTerms | None
    loss: float
    t_s: float
    truth_u5_mm: float | None = None

    @property
    def found(self) -> bool:
        return bool(np.all(self.spots.found))

    @property
    def delta_mm(self) -> F64:
        return self.spots.delta_mm

    @property
    def spot_distance_mm(self) -> float:
        return float(np.linalg.norm(self.delta_mm)) if self.found else float("nan")

    @property
    def truth_distance_mm(self) -> float | None:
        t = self.spots.truth_mm
        if t is None or not np.all(np.isfinite(t)):
            return None
        return float(np.linalg.norm(t[0] - t[1]))


OpticalSink = Callable[[str, OpticalEvaluation, Frame | None], None]


class OpticalPlant:
    """A backend seen through the feasible set, the spot and u5 readers and the loss's settings
    (``cfg``); ``twin``: the twin behind the backend (truth), or None; ``name`` labels the
    evaluations for the ``sink`` (the controller)."""

    def __init__(self, backend: Backend, feasible: FeasibleSet, spots: SpotReader, u5: U5Reader, cfg: OpticsConfig,
                 *, twin: Any | None = None, node: int = 0, name: str = "", sink: OpticalSink | None = None) -> None:
        if backend.n_ports != feasible.n_ports:
            raise DeviceError(f"backend has {backend.n_ports} ports, the feasible set {feasible.n_ports}")
        self.backend, self.feasible, self.spots, self.u5, self.cfg = backend, feasible, spots, u5, cfg
        self.twin, self.node, self.name, self.sink = twin, node, name, sink
        self.history: list[OpticalEvaluation] = []
        self._t0 = time.perf_counter()

    @property
    def n_evaluations(self) -> int:
        return len(self.history)

    def score(self, spots: SpotReading, u5_mm: float) -> tuple[LossTerms, float]:
        """The exact loss terms and total for a reading (a missing spot or u5 is penalised)."""
        s = self.cfg.settings
        delta = spots.delta_mm if np.all(spots.found) else np.array([MISSING_PENALTY_MM, 0.0])
        u5 = u5_mm if np.isfinite(u5_mm) else s.u5_target_mm + MISSING_PENALTY_MM
        terms = loss_terms(delta, u5, s.u5_target_mm, s.w_optic, s.w_shape)
        return terms, terms.total

    def evaluate(self, volts: F64, kind: str = "iterate") -> OpticalEvaluation:
        """Project ``volts`` (P,), apply, read the spots (and u5 for an iterate), score."""
        requested = np.asarray(volts, dtype=float).reshape(-1)
        safe = self.feasible.project(requested)
        if not self.feasible.is_feasible(safe):
            raise LimitError(f"{self.name}: projection failed to reach the feasible set; nothing applied")
        applied = np.asarray(self.backend.apply(safe), dtype=float)
        spots = self.spots.read()
        frame: Frame | None = None
        u5 = float("nan")
        terms: LossTerms | None = None
        loss = float("nan")
        if kind != "probe":
            u5, frame = self.u5.read(applied)
            terms, loss = self.score(spots, u5)
        truth_u5 = float(self.twin.node_dz_mm()[self.node]) if self.twin is not None else None
        ev = OpticalEvaluation(self.n_evaluations, kind, requested, applied, spots, u5, terms, loss,
                               time.perf_counter() - self._t0, truth_u5)
        self.history.append(ev)
        if self.sink is not None:
            self.sink(self.name, ev, frame)
        return ev

    def best(self) -> OpticalEvaluation:
        """The chosen point of lowest loss."""
        pool = [e for e in self.history if e.kind != "probe" and np.isfinite(e.loss)]
        if not pool:
            raise DeviceError(f"{self.name}: nothing has been evaluated yet")
        return min(pool, key=lambda e: e.loss)
