"""The tracking run in the recording: hand and sample side by side on the ``time`` timeline.

Entities (beside the sample's own, under ``tracking/``, written by :class:`metatwin.control.log.RunLog`)::

    hand/camera/left, hand/camera/right     EncodedImage (JPEG) of the palm pair, once a frame
    hand/markers/measured                   Points3D of the palm markers (palm frame, mm; the
                                            measured displacement on the rest grid, red where lost)
    hand/markers/truth                      Points3D of the twin hand's true markers
    hand/events                             TextLog: lost markers (WARN), the gesture
    tracking/frame/errors/max_abs, /rms     Scalars per frame: the frame's result (fractions of L)
    tracking/frame/iterations, /lag_ms      Scalars per frame
    tracking/events                         TextLog: one line per frame

Every frame's entities, and the sample's evaluations of that frame, sit at the hand's capture
instant on the ``time`` timeline (s); the evaluations are also on ``evaluation``, numbered across
the run.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from metatwin.control.tracking.hands import HandFrame
from metatwin.control.tracking.loop import FrameResult
from metatwin.control.tracking.palm import PalmReading

__all__ = ["TrackingRecord", "tracking_blueprint"]


def tracking_blueprint() -> rrb.Blueprint:
    """Hand and sample side by side: both pairs of images, palm markers and sample nodes in 3D,
    the per-frame errors and costs, the drive and the events."""
    return rrb.Blueprint(rrb.Tabs(rrb.Vertical(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/hand/camera/left", name="palm, left camera"),
            rrb.Spatial2DView(origin="/hand/camera/right", name="palm, right camera"),
            rrb.Spatial2DView(origin="/tracking/camera/left", name="sample, left camera"),
            rrb.Spatial2DView(origin="/tracking/camera/right", name="sample, right camera"),
        ),
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/hand/markers", name="palm markers (mm)"),
            rrb.Spatial3DView(origin="/tracking/shape", name="sample nodes (mm): target, measured, true"),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="/tracking/frame/errors", name="per frame: max |e|, RMS e (fraction of L)"),
            rrb.TimeSeriesView(origin="/tracking/frame", contents=["/tracking/frame/iterations",
                                                                   "/tracking/frame/lag_ms"],
                               name="per frame: iterations, lag (ms)"),
            rrb.BarChartView(origin="/tracking/drive/volts", name="port volts (V)"),
            rrb.TextLogView(origin="/", contents=["/events", "/tracking/events", "/hand/events"], name="events"),
        ),
        row_shares=[1.0, 1.3, 0.9],
        name="tracking",
    )), collapse_panels=False)


class TrackingRecord:
    """Writes the hand's side of each frame into the run's :class:`~metatwin.control.log.RunLog`
    (``log``); ``palm_xy_mm`` (16, 2) the markers' rest grid, ``names`` their names."""

    def __init__(self, log: Any, palm_xy_mm: NDArray[np.float64], names: tuple[str, ...]) -> None:
        self.log = log
        self.xy = np.asarray(palm_xy_mm, dtype=float)
        self.names = names

    def frame(self, hf: HandFrame, reading: PalmReading, target_mm: NDArray[np.float64],
              has_target: NDArray[np.bool_]) -> None:
        """The hand at the frame's capture instant (and the sample's target then)."""
        log, rec = self.log, self.log.rec
        log.at_time("tracking", hf.t_s, target_mm)
        for side, img in (("left", hf.frame.left), ("right", hf.frame.right)):
            data = log._jpeg(img)
            if data:
                rec.log(f"hand/camera/{side}", rr.EncodedImage(contents=data, media_type="image/jpeg"))
        valid = np.asarray(reading.valid, dtype=bool)
        colors = np.where(valid[:, None], [[230, 160, 60]], [[255, 0, 0]]).astype(np.uint8)
        rec.log("hand/markers/measured", rr.Points3D(
            np.column_stack([self.xy, np.where(valid, reading.dz_mm, 0.0)]), colors=colors, radii=1.0))
        if hf.frame.truth_mm is not None:
            rec.log("hand/markers/truth", rr.Points3D(np.asarray(hf.frame.truth_mm, dtype=float),
                                                      colors=[120, 120, 255], radii=0.6))
        if reading.lost:
            why = "; ".join(f"{self.names[i]}: {reading.reasons[i]}" for i in reading.lost)
            rec.log("hand/events", rr.TextLog(f"t = {hf.t_s:.2f} s: palm markers lost, their nodes left out of "
                                              f"the frame: {why}", level="WARN"))

    def result(self, hf: HandFrame, res: FrameResult) -> None:
        """The frame's result, at its capture instant."""
        rec = self.log.rec
        rec.set_time("time", duration=float(hf.t_s))
        rec.log("tracking/frame/errors/max_abs", rr.Scalars(res.max_abs_error))
        rec.log("tracking/frame/errors/rms", rr.Scalars(res.rms_error))
        rec.log("tracking/frame/iterations", rr.Scalars(float(res.iterations)))
        rec.log("tracking/frame/lag_ms", rr.Scalars(res.lag_ms))
        lost = f", lost markers {', '.join(res.lost_markers)}" if res.lost_markers else ""
        rec.log("tracking/events", rr.TextLog(
            f"t = {res.t_s:.2f} s ({res.gesture}): {res.iterations} iterations, {res.evaluations} evaluations, "
            f"max |e| {100 * res.max_abs_error:.2f}% L, lag {res.lag_ms:.0f} ms; {res.stop_reason}{lost}",
            level="WARN" if res.lost_markers else "INFO"))
