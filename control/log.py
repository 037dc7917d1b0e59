"""The run's rerun recording: one ``RecordingStream`` streamed to ``run.rrd`` as the run goes.

``rec.save(path, default_blueprint=...)`` is called before anything is logged, so every logged
row is on disk as it is written (a crash or Ctrl-C loses nothing already logged) and the file
opens ready to read with ``rerun run.rrd``. Entity paths, per controller ``<c>``::

    <c>/camera/left, <c>/camera/right     EncodedImage (JPEG) of both cameras
    <c>/shape/target, /measured, /truth   Points3D of the nodes (mm; measured in red where invalid)
    <c>/shape/surface                     Mesh3D of the 21 x 21 measured surface coloured by error
    <c>/metrics/loss, /max_error, /rms_error   Scalars per evaluation (errors as fractions of L)
    <c>/drive/volts, <c>/drive/currents   BarChart of port volts (V) and beam currents (mA)
    <c>/events, events                    TextLog

Timeline: ``evaluation`` (the controller's own evaluation counter, a sequence).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from metatwin.control.evaluate import Evaluation
from metatwin.control.report import interpolate
from metatwin.core.backend import Frame
from metatwin.core.samples import Sample

ERROR_SPAN = 0.05  # fraction of L at which the surface colour saturates


def blueprint(controllers: Sequence[str]) -> rrb.Blueprint:
    """One tab per controller (2 images, 3D shape, metrics, drive, events), and a comparison tab."""
    tabs: list[rrb.Container] = []
    for c in controllers:
        tabs.append(rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(origin=f"/{c}/camera/left", name="left camera"),
                rrb.Spatial2DView(origin=f"/{c}/camera/right", name="right camera"),
                rrb.Spatial3DView(origin=f"/{c}/shape", name="shape (mm)"),
                column_shares=[1, 1, 1.4],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=f"/{c}/metrics", name="loss and errors (fraction of L)"),
                rrb.BarChartView(origin=f"/{c}/drive/volts", name="port volts (V)"),
                rrb.BarChartView(origin=f"/{c}/drive/currents", name="beam currents (mA)"),
                rrb.TextLogView(origin=f"/{c}/events", name="events"),
            ),
            name=c,
        ))
    tabs.append(rrb.Vertical(
        rrb.TimeSeriesView(origin="/", contents=[f"/{c}/metrics/max_error" for c in controllers],
                           name="max |e| per evaluation"),
        rrb.TimeSeriesView(origin="/", contents=[f"/{c}/metrics/loss" for c in controllers],
                           name="loss per evaluation"),
        rrb.TextLogView(origin="/", contents=["/events", *[f"/{c}/events" for c in controllers]],
                        name="all events"),
        name="compare",
    ))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


def error_colors(err: NDArray[np.float64]) -> NDArray[np.uint8]:
    """(n, 4) RGBA: blue (−ERROR_SPAN) – white (0) – red (+ERROR_SPAN)."""
    t = np.clip(np.nan_to_num(err) / ERROR_SPAN, -1.0, 1.0)
    r = np.where(t > 0, 1.0, 1.0 + t)
    b = np.where(t < 0, 1.0, 1.0 - t)
    g = 1.0 - np.abs(t)
    return np.column_stack([r, g, b, np.ones_like(t)]).__mul__(255).astype(np.uint8)


def grid_triangles(n: int) -> NDArray[np.uint32]:
    """Two triangles per cell of an n x n row-major vertex grid."""
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    return np.concatenate([np.column_stack([a, a + 1, a + n]),
                           np.column_stack([a + 1, a + n + 1, a + n])]).astype(np.uint32)


def surface_available() -> bool:
    try:
        from metatwin.control.vision.surface import interpolate_surface  # noqa: F401
    except ImportError:
        return False
    return True


class RunLog:
    """The recording of one run; use as the evaluation sink (``log(controller, evaluation, frame)``).

    ``current_matrix_ma_per_v`` (B, P) gives the beam currents shown for the applied volts.
    Camera images are logged for the points a controller chose (``kind == "iterate"``), every
    ``images_every``-th of them, never for finite-difference or identification probes (a 4x4
    experiment-driven run measures ~500 probes: their images would make the file ~0.3 GB).
    ``layout``: the recording's default blueprint instead of :func:`blueprint` (a tracking run's
    hand-and-sample layout, :func:`metatwin.control.tracking.record.tracking_blueprint`).
    """

    def __init__(self, path: str | Path, sample: Sample, controllers: Sequence[str],
                 current_matrix_ma_per_v: NDArray[np.float64], *, recording_name: str = "metatwin run",
                 jpeg_quality: int = 85, images_every: int = 1, surface: bool = True,
                 layout: rrb.Blueprint | None = None) -> None:
        self.path = Path(path)
        self.sample = sample
        self.current_matrix = np.asarray(current_matrix_ma_per_v, dtype=float)
        self.jpeg_quality = int(jpeg_quality)
        self.images_every = max(1, int(images_every))
        self.surface = surface and surface_available()
        self.targets: dict[str, NDArray[np.float64]] = {}
        self._iterates: dict[str, int] = {}
        self.rec = rr.RecordingStream("metatwin", recording_id=None)
        self.rec.save(self.path, default_blueprint=layout if layout is not None else blueprint(controllers))
        self.rec.send_recording_name(recording_name)
        self._triangles = grid_triangles(21)
        if surface and not self.surface:
            self.text("no surface mesh: metatwin.control.vision.surface is not available", level="WARN")

    def text(self, message: str, controller: str = "", level: str = "INFO") -> None:
        self.rec.log(f"{controller}/events" if controller else "events", rr.TextLog(message, level=level))

    def target(self, controller: str, target_mm: NDArray[np.float64]) -> None:
        """Log the target nodes once (static) for ``controller``."""
        self.targets[controller] = np.asarray(target_mm, dtype=float)
        pts = np.column_stack([self.sample.node_xy_mm, target_mm])
        self.rec.log(f"{controller}/shape/target", rr.Points3D(pts, colors=[60, 200, 60], radii=0.25),
                     static=True)

    def at_time(self, controller: str, t_s: float, target_mm: NDArray[np.float64]) -> None:
        """Put what follows on the ``time`` timeline at ``t_s`` (s, device time) and log the
        target that holds then (a target that moves: a sequence)."""
        self.rec.set_time("time", duration=float(t_s))
        self.targets[controller] = np.asarray(target_mm, dtype=float)
        pts = np.column_stack([self.sample.node_xy_mm, target_mm])
        self.rec.log(f"{controller}/shape/target", rr.Points3D(pts, colors=[60, 200, 60], radii=0.25))

    def _jpeg(self, rgb: NDArray[np.uint8]) -> bytes:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return bytes(buf) if ok else b""

    def __call__(self, controller: str, ev: Evaluation, frame: Frame) -> None:
        rec = self.rec
        rec.set_time("evaluation", sequence=ev.index)
        n_iter = self._iterates.get(controller, 0)
        if ev.kind == "iterate":
            self._iterates[controller] = n_iter + 1
        if ev.kind == "iterate" and n_iter % self.images_every == 0:
            for side, img in (("left", frame.left), ("right", frame.right)):
                data = self._jpeg(img)
                if data:
                    rec.log(f"{controller}/camera/{side}", rr.EncodedImage(contents=data, media_type="image/jpeg"))
        xy = self.sample.node_xy_mm
        colors = np.where(ev.valid[:, None], [[220, 120, 30]], [[255, 0, 0]]).astype(np.uint8)
        rec.log(f"{controller}/shape/measured",
                rr.Points3D(np.column_stack([xy, np.where(ev.valid, ev.dz_mm, 0.0)]), colors=colors, radii=0.2))
        if ev.truth_dz_mm is not None:
            rec.log(f"{controller}/shape/truth",
                    rr.Points3D(np.column_stack([xy, ev.truth_dz_mm]), colors=[120, 120, 255], radii=0.12))
        target = self.targets.get(controller)
        if self.surface and target is not None and ev.kind == "iterate":
            x, y, z = interpolate(self.sample, np.where(ev.valid, ev.dz_mm, target))
            _, _, zt = interpolate(self.sample, target)
            verts = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
            err = ((z - zt) / self.sample.length_mm).ravel()
            n = x.shape[0]
            tri = self._triangles if n == 21 else grid_triangles(n)
            rec.log(f"{controller}/shape/surface",
                    rr.Mesh3D(vertex_positions=verts, triangle_indices=tri, vertex_colors=error_colors(err)))
        rec.log(f"{controller}/metrics/loss", rr.Scalars(ev.loss))
        rec.log(f"{controller}/metrics/max_error", rr.Scalars(ev.max_abs_error))
        rec.log(f"{controller}/metrics/rms_error", rr.Scalars(ev.rms_error))
        rec.log(f"{controller}/drive/volts", rr.BarChart(ev.applied_v))
        rec.log(f"{controller}/drive/currents", rr.BarChart(self.current_matrix @ ev.applied_v))
        if ev.n_invalid:
            bad = [self.sample.node_names[i] for i in np.flatnonzero(~ev.valid)]
            self.text(f"evaluation {ev.index}: invalid nodes left out: {', '.join(bad)}", controller, "WARN")

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def log_response(path: str | Path, sample: Sample, t_ms: NDArray[np.float64], dz_mm: NDArray[np.float64],
                 final_mm: NDArray[np.float64], summary: Sequence[str]) -> None:
    """The recording of one time response (``metatwin response --out``), on the timeline ``time``
    (the response's own time)::

        response/shape/nodes          Points3D of the nodes (x, y in the sample frame, z = height
                                      from the starting state, mm) at every sample
        response/shape/final          Points3D of the quasi-static equilibrium (static)
        response/node_dz/<node>       Scalars: each node's height (mm)
        events                        TextLog: the summary (static)
    """
    rec = rr.RecordingStream("metatwin", recording_id=None)
    rec.save(Path(path), default_blueprint=rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="/response/shape", name="nodes (mm)"),
        rrb.TimeSeriesView(origin="/response/node_dz", name="node heights (mm)"),
        rrb.TextLogView(origin="/events", name="summary"),
        column_shares=[1.2, 1.4, 0.8]), collapse_panels=False))
    rec.send_recording_name("metatwin response")
    xy = sample.node_xy_mm
    t_s = np.asarray(t_ms, dtype=float) * 1e-3
    rec.log("response/shape/final", rr.Points3D(np.column_stack([xy, final_mm]), colors=[60, 200, 60], radii=0.25),
            static=True)
    rec.log("events", rr.TextLog("\n".join(summary)), static=True)
    for j, name in enumerate(sample.node_names):
        rec.send_columns(f"response/node_dz/{name}", indexes=[rr.TimeColumn("time", duration=t_s)],
                         columns=rr.Scalars.columns(scalars=np.asarray(dz_mm[:, j], dtype=float)))
    for k, t in enumerate(t_s):
        rec.set_time("time", duration=float(t))
        rec.log("response/shape/nodes", rr.Points3D(np.column_stack([xy, dz_mm[k]]), colors=[220, 120, 30], radii=0.2))
    rec.flush()
    rec.disconnect()
