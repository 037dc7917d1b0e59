"""How a loop turns a captured frame into node displacements: an injected ``measure(frame)``.

A measure callable returns a :class:`Reading`-like value with ``dz_mm`` (K,) and ``valid`` (K,)
(bool). Nodes that are not valid are never used: the loss leaves them out and the run reports them.

Two sources:

- ``"vision"`` (default for twin, hil and rig): the stereo pipeline of ``metatwin.control.vision``, against a
  flat reference frame captured after a reset (as the paper measures heights).
- ``"truth"``: the twin's ground truth ``frame.truth_dz_mm``, for quick rehearsals and tests; a rig
  frame has none and is refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Backend, Frame
from metatwin.core.errors import ConfigError, DeviceError

SOURCES = ("vision", "truth")


class ReadingLike(Protocol):
    @property
    def dz_mm(self) -> NDArray[np.float64]: ...

    @property
    def valid(self) -> NDArray[np.bool_]: ...


@dataclass(frozen=True)
class Reading:
    """Node displacements ``dz_mm`` (K,) (mm, +z out of plane) and which are ``valid`` (K,)."""

    dz_mm: NDArray[np.float64]
    valid: NDArray[np.bool_]


Measure = Callable[[Frame], ReadingLike]


def truth_measure(frame: Frame) -> Reading:
    """Ground truth of a twin frame (every node valid)."""
    if frame.truth_dz_mm is None:
        raise DeviceError("measurement.source = 'truth' needs a twin frame; this backend gives no truth")
    dz = np.asarray(frame.truth_dz_mm, dtype=float)
    return Reading(dz, np.ones(dz.shape, dtype=bool))


class StereoMeasure:
    """``measure(frame)`` of :func:`vision_measure`; ``reference_images``: the averaged flat
    (left, right) frames it measures against, so another process can measure against the same."""

    def __init__(self, fn: Measure, reference_images: tuple[NDArray[np.uint8], NDArray[np.uint8]]) -> None:
        self._fn = fn
        self.reference_images = reference_images

    def __call__(self, frame: Frame) -> ReadingLike:
        return self._fn(frame)


def vision_measure(backend: Backend, sample: Any, calibration_path: str | Path, reference_frames: int = 4,
                   flat_from: Backend | None = None,
                   reference_images: tuple[NDArray[np.uint8], NDArray[np.uint8]] | None = None) -> StereoMeasure:
    """A stereo measure against a flat reference: resets ``flat_from`` (default ``backend``: the
    same device; another twin where the plant's perturbation came after the reference, seen by
    the same cameras), captures ``reference_frames``
    frames of the flat state and averages them into the reference (its noise would otherwise bias
    every later measurement of a node the same way), and returns ``measure(frame)`` built on
    ``metatwin.control.vision``: node displacements (mm) along the sample normal; nodes that are not found,
    found twice, hidden or inconsistent between the views come back invalid. The measure tracks:
    each node is searched within ``track_mm`` of its last valid position first (the flat one at
    the start and after a loss), then over the whole range where it is lost there.
    ``reference_images``: measure against these averaged flat (left, right) frames instead of
    capturing them (a worker process measuring as its parent does)."""
    try:
        from metatwin.control.vision.calibration import load_calibration
        from metatwin.control.vision.collect import average_images
        from metatwin.control.vision.measure import Measurement, make_reference, measure
    except ImportError as exc:
        raise ConfigError(
            f"measurement.source = 'vision' needs metatwin.control.vision ({exc}); use measurement.source = 'truth'"
        ) from None
    if reference_frames < 1:
        raise ConfigError(f"vision measure: reference_frames must be >= 1, got {reference_frames}")
    cal = load_calibration(calibration_path)
    if reference_images is None:
        source = backend if flat_from is None else flat_from
        source.reset()
        flats = [source.capture() for _ in range(reference_frames)]
        reference_images = (average_images([f.left for f in flats]), average_images([f.right for f in flats]))
    ref = make_reference(reference_images[0], reference_images[1], cal, sample)

    k = len(ref.xyz_mm)
    prior = Measurement(np.zeros(k), ref.xyz_mm.copy(), np.ones(k, dtype=bool), np.zeros(k),
                        np.zeros((k, 2)), np.zeros((k, 2)), ("",) * k)

    def _measure(frame: Frame) -> ReadingLike:
        # each node is searched within track_mm of its last valid position first (the flat one at
        # the start): a second marker-like feature millimetres away cannot then pair into a second
        # consistent match; a node lost there is searched over the whole range once more
        m = measure(frame.left, frame.right, cal, ref, sample, previous=prior)
        dz, xyz, valid = np.array(m.dz_mm, dtype=float), np.array(m.xyz_mm, dtype=float), np.array(m.valid)
        if not valid.all():
            full = measure(frame.left, frame.right, cal, ref, sample)
            take = ~valid & np.asarray(full.valid)
            dz[take], xyz[take], valid[take] = full.dz_mm[take], full.xyz_mm[take], True
        prior.xyz_mm[:] = np.where(valid[:, None], xyz, ref.xyz_mm)  # a lost node: back to its flat place
        return Reading(dz, valid)

    return StereoMeasure(_measure, reference_images)
