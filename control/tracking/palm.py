"""The palm's 16 markers: their grid, their measurement, and their mapping onto the sample's nodes.

**Grid.** The palm markers form a 4 x 4 grid of pitch a0 (the paper's 15 mm), named and ordered as
a sample's nodes (``n{r}_{c}``, row-major, image right = +x, image up = +y): :func:`palm_grid` is
that grid as a :class:`~metatwin.core.samples.Sample` (size 5 a0 on each side, as a sample's
nodes sit one pitch in from its edges), which is all the stereo pipeline needs to know of it.

**Measurement** (:func:`palm_measure`): the same code as the sample's (``metatwin.control.vision``:
blob detection, template matching, triangulation, validity flags), with the palm pair's own
calibration, against a reference made of the hand at rest (``reference_frames`` frames averaged):
the zero of every palm displacement is the rest pose. Each marker is searched within
``track_mm`` of its last valid position along the palm normal, then over +-``dz_range_mm`` around
the rest pose where it is lost there. A marker that is not found, found twice, hidden or
inconsistent comes back invalid with its reason. A match may fall ``max_score_drop`` = 0.2 below
the frame's median before the marker counts as partly hidden (the sample's limit is 0.1: the
palm's markers tilt with its strips and match their flat templates a little less).

**Mapping** (:class:`PalmMapping`): palm marker ``n{r}_{c}`` drives sample node ``n{r}_{c}``:

    u*_i = clip(gain * dz_i, -clip L, +clip L)        (mm)

``dz_i`` the marker's displacement (mm) along the palm's rest normal from the rest pose, ``gain``
the sample's pitch over the palm's (3.6 / 15 = 0.24 for the 4 x 4: the palm is scaled onto the
sample) unless the scenario sets one, and the clip keeps each target inside what the sample can
reach. A lost marker gives no target: its node is left out of the frame's loss (and reported),
never filled in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Frame
from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.samples import GeometrySpec, Sample

__all__ = ["PalmMapping", "PalmReading", "PalmSource", "palm_grid", "palm_measure", "truth_palm_measure"]

F64 = NDArray[np.float64]


def palm_grid(pitch_mm: float = 15.0) -> Sample:
    """The palm's 4 x 4 marker grid of pitch ``pitch_mm`` (mm) as a sample's node grid."""
    if not pitch_mm > 0:
        raise ConfigError(f"palm: the marker pitch must be > 0 mm, got {pitch_mm!r}")
    return Sample("palm", GeometrySpec(4, 4, 5.0 * pitch_mm, 5.0 * pitch_mm))


@dataclass(frozen=True, eq=False)
class PalmReading:
    """One palm frame: ``dz_mm`` (16,) marker displacements from the rest pose along its normal
    (NaN where invalid), ``valid`` (16,), ``reasons`` (why each invalid marker is, "" else) and
    ``xyz_mm`` (16, 3) marker positions in the palm frame (NaN where not found)."""

    dz_mm: F64
    valid: NDArray[np.bool_]
    reasons: tuple[str, ...]
    xyz_mm: F64

    @property
    def lost(self) -> tuple[int, ...]:
        return tuple(int(i) for i in np.flatnonzero(~self.valid))


class PalmSource(Protocol):
    """What the palm's reference needs: the hand put at rest (or the operator asked to hold it
    there) and a stereo capture."""

    def reset(self) -> None: ...

    def capture(self) -> Frame: ...


PalmMeasure = Callable[[Frame], PalmReading]


def truth_palm_measure(frame: Frame) -> PalmReading:
    """The twin hand's ground truth (every marker valid)."""
    if frame.truth_dz_mm is None or frame.truth_mm is None:
        raise DeviceError("tracking.source = 'truth' needs the twin's hand; these palm cameras give no truth")
    dz = np.asarray(frame.truth_dz_mm, dtype=float)
    return PalmReading(dz, np.ones(dz.shape, dtype=bool), ("",) * dz.size, np.asarray(frame.truth_mm, dtype=float))


def palm_measure(source: PalmSource, calibration: Any, grid: Sample, *, dz_range_mm: float = 15.0,
                 track_mm: float = 6.0, reference_frames: int = 4, max_score_drop: float = 0.2) -> PalmMeasure:
    """The palm's stereo measure (see the module doc): puts ``source`` at rest, averages
    ``reference_frames`` captures into the reference and returns ``measure(frame)``.
    ``calibration``: a :class:`~metatwin.control.vision.calibration.StereoCalibration` of the palm
    pair."""
    from metatwin.control.vision.collect import average_images
    from metatwin.control.vision.measure import Measurement, MeasureParams, make_reference, measure

    if reference_frames < 1:
        raise ConfigError(f"palm: reference_frames must be >= 1, got {reference_frames}")
    params = MeasureParams(dz_range_mm=dz_range_mm, track_mm=track_mm, max_score_drop=max_score_drop)
    source.reset()
    flats = [source.capture() for _ in range(reference_frames)]
    ref = make_reference(average_images([f.left for f in flats]), average_images([f.right for f in flats]),
                         calibration, grid, params)
    k = grid.n_nodes
    prior = Measurement(np.zeros(k), ref.xyz_mm.copy(), np.ones(k, dtype=bool), np.zeros(k),
                        np.zeros((k, 2)), np.zeros((k, 2)), ("",) * k)

    def _measure(frame: Frame) -> PalmReading:
        m = measure(frame.left, frame.right, calibration, ref, grid, previous=prior, params=params)
        dz, xyz, valid = np.array(m.dz_mm, dtype=float), np.array(m.xyz_mm, dtype=float), np.array(m.valid)
        reasons = list(m.reasons)
        if not valid.all():  # lost near its last place: searched over the whole range once more
            full = measure(frame.left, frame.right, calibration, ref, grid, params=params)
            take = ~valid & np.asarray(full.valid)
            dz[take], xyz[take], valid[take] = full.dz_mm[take], full.xyz_mm[take], True
            reasons = ["" if valid[i] else reasons[i] or full.reasons[i] for i in range(k)]
        prior.xyz_mm[:] = np.where(valid[:, None], xyz, ref.xyz_mm)
        return PalmReading(np.where(valid, dz, np.nan), valid, tuple(reasons), xyz)

    return _measure


@dataclass(frozen=True)
class PalmMapping:
    """Palm marker displacements (mm) -> sample node targets (mm): ``gain`` (sample mm per palm
    mm) and the clip ``clip_mm`` (mm, symmetric)."""

    gain: float
    clip_mm: float

    def __post_init__(self) -> None:
        if not (self.gain > 0 and self.clip_mm > 0):
            raise ConfigError(f"palm mapping: gain and clip must be > 0, got {self.gain!r}, {self.clip_mm!r}")

    def targets(self, reading: PalmReading) -> tuple[F64, NDArray[np.bool_], NDArray[np.bool_]]:
        """(K,) node targets (mm; 0 where the marker is lost), (K,) which have one, and (K,)
        which were clipped."""
        valid = np.asarray(reading.valid, dtype=bool) & np.isfinite(reading.dz_mm)
        raw = self.gain * np.where(valid, reading.dz_mm, 0.0)
        out = np.clip(raw, -self.clip_mm, self.clip_mm)
        return out, valid, np.abs(raw) > self.clip_mm
