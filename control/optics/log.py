"""The optical task in the run's rerun recording (the run's ``RunLog`` stream, ``log.rec``).

Entity paths, per controller ``<c>`` (timeline ``evaluation``)::

    <c>/top/image                  EncodedImage (JPEG): the top camera's image of the screen
    <c>/top/image/spots            Points2D: the spots found (px), in their lasers' colours
    <c>/camera/left, /right        EncodedImage: the stereo pair (the points where u5 was measured)
    <c>/scene/beams                LineStrips3D: each beam, laser -> patch -> screen (mm, the twin's
                                   traced beams over its deformed sample)
    <c>/scene/patches              Boxes3D: the patches, posed
    <c>/scene/screen               LineStrips3D: the screen's outline
    <c>/metrics/optic, /shape, /loss   Scalars: the loss's two terms and their sum
    <c>/metrics/spot_distance_mm, /u5_mm   Scalars
    <c>/drive/volts                BarChart (V)
    profiles/<which>               LineStrips3D: the centre line's profile (x, 0, dz) of the
                                   highest, lowest and optimised answers (static)

Only the points a loop chose carry images; probes log their numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from metatwin.control.optics.plant import OpticalEvaluation
from metatwin.core.backend import Frame
from metatwin.core.optics import OpticalBench

__all__ = ["COLORS_RGB", "OpticsLog", "optics_blueprint"]

COLORS_RGB = {"red": (255, 40, 40), "green": (40, 220, 40), "blue": (60, 90, 255)}


def optics_blueprint(controllers: Sequence[str]) -> rrb.Blueprint:
    """One tab per controller (top camera, one stereo view, the 3D scene, the loss terms, the
    volts, events) and a tab of the centre-line profiles."""
    tabs: list[rrb.Container] = []
    for c in controllers:
        tabs.append(rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(origin=f"/{c}/top", name="top camera (screen)"),
                rrb.Spatial2DView(origin=f"/{c}/camera/left", name="left camera"),
                rrb.Spatial3DView(origin=f"/{c}/scene", name="beams over the sample (mm)"),
                column_shares=[1.2, 1, 1.4],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=f"/{c}/metrics", name="loss terms, d (mm), u5 (mm)"),
                rrb.BarChartView(origin=f"/{c}/drive/volts", name="port volts (V)"),
                rrb.TextLogView(origin=f"/{c}/events", name="events"),
            ),
            name=c,
        ))
    tabs.append(rrb.Vertical(
        rrb.Spatial3DView(origin="/profiles", name="centre-line profiles (x, 0, dz) mm"),
        rrb.TextLogView(origin="/", contents=["/events", *[f"/{c}/events" for c in controllers]], name="events"),
        name="profiles",
    ))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


class OpticsLog:
    """The optical loops' sink: ``(controller, evaluation, stereo frame or None)``.

    ``rec``: the run's recording stream; ``bench``: the optical set-up; ``twin``: the plant's twin
    (its traced beams and posed patches are drawn), or None on the rig."""

    def __init__(self, rec: Any, bench: OpticalBench, colors: Sequence[str], twin: Any | None = None,
                 jpeg_quality: int = 85) -> None:
        self.rec, self.bench, self.colors, self.twin, self.q = rec, bench, list(colors), twin, int(jpeg_quality)
        self._screen_logged: set[str] = set()

    def _jpeg(self, rgb: NDArray[np.uint8]) -> bytes:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.q])
        return bytes(buf) if ok else b""

    def text(self, message: str, controller: str = "", level: str = "INFO") -> None:
        self.rec.log(f"{controller}/events" if controller else "events", rr.TextLog(message, level=level))

    def __call__(self, controller: str, ev: OpticalEvaluation, frame: Frame | None) -> None:
        rec = self.rec
        rec.set_time("evaluation", sequence=ev.index)
        chosen = ev.kind != "probe"
        if chosen and ev.spots.image is not None:
            data = self._jpeg(ev.spots.image)
            if data:
                rec.log(f"{controller}/top/image", rr.EncodedImage(contents=data, media_type="image/jpeg"))
            if ev.spots.spots_px is not None:
                ok = np.all(np.isfinite(ev.spots.spots_px), axis=1)
                rec.log(f"{controller}/top/image/spots",
                        rr.Points2D(ev.spots.spots_px[ok], radii=6.0,
                                    colors=[COLORS_RGB[c] for c, k in zip(self.colors, ok, strict=True) if k]))
        if chosen and frame is not None:
            for side, img in (("left", frame.left), ("right", frame.right)):
                data = self._jpeg(img)
                if data:
                    rec.log(f"{controller}/camera/{side}", rr.EncodedImage(contents=data, media_type="image/jpeg"))
        if chosen and self.twin is not None and getattr(self.twin, "optics", None) is not None:
            self._scene(controller)
        if ev.terms is not None:
            rec.log(f"{controller}/metrics/optic", rr.Scalars(ev.terms.optic))
            rec.log(f"{controller}/metrics/shape", rr.Scalars(ev.terms.shape))
            rec.log(f"{controller}/metrics/loss", rr.Scalars(ev.loss))
        if ev.found:
            rec.log(f"{controller}/metrics/spot_distance_mm", rr.Scalars(ev.spot_distance_mm))
        if np.isfinite(ev.u5_mm):
            rec.log(f"{controller}/metrics/u5_mm", rr.Scalars(ev.u5_mm))
        rec.log(f"{controller}/drive/volts", rr.BarChart(ev.applied_v))

    def _scene(self, controller: str) -> None:
        rec, twin = self.rec, self.twin
        assert twin is not None
        if controller not in self._screen_logged:
            scr = self.bench.screen
            c = [scr.world_mm(np.array(p)) for p in ((-scr.half_u_mm, -scr.half_v_mm), (scr.half_u_mm, -scr.half_v_mm),
                                                     (scr.half_u_mm, scr.half_v_mm), (-scr.half_u_mm, scr.half_v_mm))]
            rec.log(f"{controller}/scene/screen", rr.LineStrips3D([[*c, c[0]]], colors=[200, 200, 200]), static=True)
            self._screen_logged.add(controller)
        strips, colors = [], []
        for laser, tr in zip(self.bench.lasers, twin.optics.trace(), strict=True):
            rgb = COLORS_RGB.get(laser.color, (255, 255, 255))
            if np.all(np.isfinite(tr.hit_mm)):
                end = tr.spot_world_mm if tr.ok else tr.hit_mm + 60.0 * tr.reflected
                strips.append([laser.source_mm, tr.hit_mm, end])
            else:
                far = laser.source_mm + 2.0 * float(np.linalg.norm(laser.source_mm)) * laser.direction
                strips.append([laser.source_mm, far])
            colors.append(rgb)
        rec.log(f"{controller}/scene/beams", rr.LineStrips3D(strips, colors=colors, radii=0.05))
        centres, rot = twin.patch_poses()
        half = 0.5 * twin.sample.sample.patch_mm
        quats = [_quat_xyzw(r) for r in rot]
        rec.log(f"{controller}/scene/patches",
                rr.Boxes3D(centers=centres, half_sizes=[[half, half, 0.01]] * len(centres),
                           quaternions=[rr.Quaternion(xyzw=q) for q in quats], colors=[230, 180, 70]))

    def profiles(self, profiles: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]) -> None:
        """Log the centre-line profiles ``{name: (x (n,), dz (n,))}`` (mm), static."""
        palette = {"highest": (60, 110, 255), "lowest": (60, 200, 60), "optimised": (255, 150, 30)}
        for name, (x, dz) in profiles.items():
            pts = np.column_stack([x, np.zeros_like(x), dz])
            self.rec.log(f"profiles/{name}", rr.LineStrips3D([pts], colors=[palette.get(name, (200, 200, 200))]),
                         static=True)

    def stereo_nodes(self, x_mm: NDArray[np.float64], dz_mm: NDArray[np.float64]) -> None:
        """The stereo-measured nodes of the optimised answer on the centre line (static)."""
        self.rec.log("profiles/optimised_stereo", rr.Points3D(np.column_stack([x_mm, np.zeros_like(x_mm), dz_mm]),
                                                              colors=[0, 0, 0], radii=0.12), static=True)


def _quat_xyzw(rot: NDArray[np.float64]) -> list[float]:
    """(x, y, z, w) of a rotation matrix (3, 3) (rerun's order)."""
    m = np.asarray(rot, dtype=float)
    w = np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2.0
    if w > 1e-6:
        return [(m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w), w]
    x = np.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2.0
    return [x, (m[0, 1] + m[1, 0]) / (4 * x), (m[0, 2] + m[2, 0]) / (4 * x), (m[2, 1] - m[1, 2]) / (4 * x)]
