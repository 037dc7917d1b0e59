"""Laser beams, mirror patches and a screen: the reflection geometry (pure numpy, mm).

A beam is a ray: a source point, a unit direction and a radius. It meets the sample's mirror
patches (rectangles in 3D, :class:`Rect`), is reflected specularly by the one it hits
(``d' = d - 2 (d . n) n``) and lands on the screen (another :class:`Rect`), where its spot is the
ellipse the beam's cylinder cuts out of the screen plane. :func:`trace_beam` does the whole path
and says what happened: ``hit`` (one patch, spot on the screen), ``miss`` (no patch), ``multiple``
(the ray crosses two patches: reported, not guessed), ``off screen`` (the reflected ray misses the
screen rectangle or runs away from it).

Directions (sample frame: x along the rows, y along the columns, z out of the sample towards the
cameras): :func:`beam_direction` takes the paper's two incident angles as ``theta_z_deg``, the
angle between the incoming beam and the sample normal (0: straight down), and ``theta_x_deg``,
the azimuth of its travel in the sample plane, from +x towards +y.

The screen's frame: centre ``c``, unit in-plane axes ``u``, ``v`` and the normal ``n = u x v``
that points away from the side the beams arrive on (towards a camera that looks at the screen's
back through the paper). A point's screen coordinates are ``((p - c) . u, (p - c) . v)`` (mm).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

__all__ = [
    "BeamTrace",
    "Laser",
    "OpticalBench",
    "Rect",
    "ScreenFrame",
    "beam_direction",
    "flat_patches",
    "patches_from_poses",
    "ray_rect",
    "reflect",
    "screen_rect",
    "spot_axes",
    "trace_beam",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Rect:
    """A rectangle in space: centre (3,) mm, unit in-plane axes ``u``, ``v`` (3,), half sides (mm)."""

    centre_mm: F64
    u: F64
    v: F64
    half_u_mm: float
    half_v_mm: float

    @property
    def normal(self) -> F64:
        """The unit normal ``u x v``."""
        n = np.cross(self.u, self.v)
        return np.asarray(n / np.linalg.norm(n))

    def local_mm(self, point_mm: F64) -> F64:
        """(2,) coordinates of a point along ``u`` and ``v`` from the centre (mm)."""
        d = np.asarray(point_mm, dtype=float) - self.centre_mm
        return np.array([float(d @ self.u), float(d @ self.v)])

    def world_mm(self, local_mm: F64) -> F64:
        """(3,) the point at local coordinates (2,) (mm)."""
        a, b = np.asarray(local_mm, dtype=float)
        return np.asarray(self.centre_mm + a * self.u + b * self.v)


def _unit(v: F64, what: str) -> F64:
    a = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(a))
    if not (n > 0 and np.isfinite(n)):
        raise ConfigError(f"{what}: expected a finite, non-zero 3-vector, got {a.tolist()}")
    return a / n


def beam_direction(theta_x_deg: float, theta_z_deg: float) -> F64:
    """(3,) unit direction of an incoming beam: ``theta_z_deg`` from the sample normal (0 <= it <
    90: downwards), travelling in the sample plane along the azimuth ``theta_x_deg`` (from +x
    towards +y)."""
    if not (math.isfinite(theta_x_deg) and math.isfinite(theta_z_deg)):
        raise ConfigError(f"beam angles must be finite, got theta_x = {theta_x_deg!r}, theta_z = {theta_z_deg!r} deg")
    if not 0.0 <= theta_z_deg < 90.0:
        raise ConfigError(f"theta_z_deg must be in [0, 90) (a beam coming down onto the sample), got {theta_z_deg!r}")
    tz, tx = math.radians(theta_z_deg), math.radians(theta_x_deg)
    return np.array([math.sin(tz) * math.cos(tx), math.sin(tz) * math.sin(tx), -math.cos(tz)])


def reflect(direction: F64, normal: F64) -> F64:
    """(3,) specular reflection of ``direction`` off a mirror of unit ``normal``."""
    d = np.asarray(direction, dtype=float)
    n = np.asarray(normal, dtype=float)
    return np.asarray(d - 2.0 * float(d @ n) * n)


def ray_rect(origin_mm: F64, direction: F64, rect: Rect, eps: float = 1e-12) -> tuple[float, F64] | None:
    """Where the ray ``origin + t d`` (t > 0) crosses ``rect``: ``(t, local (2,))``, or None."""
    n = rect.normal
    d = np.asarray(direction, dtype=float)
    dn = float(d @ n)
    if abs(dn) < eps:
        return None
    t = float((rect.centre_mm - np.asarray(origin_mm, dtype=float)) @ n) / dn
    if not t > eps:
        return None
    local = rect.local_mm(np.asarray(origin_mm, dtype=float) + t * d)
    if abs(local[0]) <= rect.half_u_mm and abs(local[1]) <= rect.half_v_mm:
        return t, local
    return None


def spot_axes(direction: F64, screen: Rect, radius_mm: float) -> tuple[F64, float, float]:
    """The ellipse a beam of ``radius_mm`` along ``direction`` cuts from the screen plane: its major
    axis (3,) (the beam's direction projected on the plane), semi-major and semi-minor (mm)."""
    d = np.asarray(direction, dtype=float)
    n = screen.normal
    cos_a = abs(float(d @ n))
    along = d - float(d @ n) * n
    norm = float(np.linalg.norm(along))
    major = along / norm if norm > 1e-12 else screen.u
    return major, radius_mm / max(cos_a, 1e-6), radius_mm


@dataclass(frozen=True)
class BeamTrace:
    """One beam's path: ``status`` (``hit``, ``miss``, ``multiple``, ``off screen``); the patch it
    hit (index, -1 if none), the hit point (3,) and its local coordinates on the patch (2,), the
    reflected direction (3,), the spot's centre on the screen in screen coordinates (2,) and in
    space (3,) (NaN unless ``hit``); ``edge_margin_mm``: how far the beam's footprint stays inside
    the patch (negative: part of the beam passes its edge)."""

    status: str
    patch: int
    hit_mm: F64
    hit_local_mm: F64
    reflected: F64
    spot_mm: F64
    spot_world_mm: F64
    edge_margin_mm: float

    @property
    def ok(self) -> bool:
        return self.status == "hit"


_NAN3 = np.full(3, np.nan)
_NAN2 = np.full(2, np.nan)


def trace_beam(source_mm: F64, direction: F64, radius_mm: float, patches: Sequence[Rect],
               screen: Rect) -> BeamTrace:
    """The path of one beam from ``source_mm`` along the unit ``direction``: which of ``patches``
    it hits, its reflection, and its spot on ``screen`` (see :class:`BeamTrace`)."""
    src = np.asarray(source_mm, dtype=float)
    d = np.asarray(direction, dtype=float)
    hits = [(k, *h) for k, r in enumerate(patches) if (h := ray_rect(src, d, r)) is not None]
    if not hits:
        return BeamTrace("miss", -1, _NAN3, _NAN2, _NAN3, _NAN2, _NAN3, float("nan"))
    if len(hits) > 1:
        return BeamTrace("multiple", -1, _NAN3, _NAN2, _NAN3, _NAN2, _NAN3, float("nan"))
    k, t, local = hits[0]
    rect = patches[k]
    point = src + t * d
    n = rect.normal
    refl = reflect(d, n)
    # the footprint on the patch: an ellipse, semi-axes a along the beam's trace, b across it
    major, a, b = spot_axes(d, rect, radius_mm)
    minor = np.cross(n, major)
    reach_u = math.hypot(a * float(major @ rect.u), b * float(minor @ rect.u))
    reach_v = math.hypot(a * float(major @ rect.v), b * float(minor @ rect.v))
    margin = min(rect.half_u_mm - abs(local[0]) - reach_u, rect.half_v_mm - abs(local[1]) - reach_v)
    on = ray_rect(point, refl, screen)
    if on is None:
        return BeamTrace("off screen", k, point, local, refl, _NAN2, _NAN3, margin)
    ts, spot = on
    return BeamTrace("hit", k, point, local, refl, spot, point + ts * refl, margin)


def patches_from_poses(centres_mm: F64, rotations: F64, size_mm: float) -> list[Rect]:
    """Square patches of side ``size_mm`` at ``centres_mm`` (K, 3) with axes the columns of
    ``rotations`` (K, 3, 3) (x, y in plane, z the normal)."""
    rot = np.asarray(rotations, dtype=float)
    half = 0.5 * size_mm
    return [Rect(np.asarray(c, dtype=float), r[:, 0], r[:, 1], half, half)
            for c, r in zip(np.asarray(centres_mm, dtype=float), rot, strict=True)]


def flat_patches(node_xy_mm: F64, size_mm: float, z_mm: float = 0.0) -> list[Rect]:
    """The patches of a flat sample: squares of ``size_mm`` at the nodes (K, 2), at height ``z_mm``."""
    xy = np.asarray(node_xy_mm, dtype=float)
    centres = np.column_stack([xy, np.full(len(xy), z_mm)])
    return patches_from_poses(centres, np.repeat(np.eye(3)[None], len(xy), axis=0), size_mm)


def screen_rect(centre_mm: F64, facing: F64, width_mm: float, height_mm: float) -> Rect:
    """The screen: centre (3,) mm, ``facing`` (3,) the direction from the screen towards the side
    the beams arrive on (e.g. down towards the sample), ``width_mm`` along ``u`` and ``height_mm``
    along ``v``. ``u`` is the sample's +x projected on the screen (+y where the screen faces
    along x); ``v = u x facing``, so that seen from behind the screen (from ``-facing``) ``u``
    points right and ``v`` up, and the normal ``u x v`` is ``-facing``."""
    f = _unit(facing, "screen facing")
    x = np.array([1.0, 0.0, 0.0])
    u = x - float(x @ f) * f
    if float(np.linalg.norm(u)) < 1e-6:
        y = np.array([0.0, 1.0, 0.0])
        u = y - float(y @ f) * f
    u = u / np.linalg.norm(u)
    v = np.cross(u, f)
    return Rect(np.asarray(centre_mm, dtype=float).reshape(3), u, v, 0.5 * width_mm, 0.5 * height_mm)


@dataclass(frozen=True)
class Laser:
    """One laser of the bench: its ``name``, ``color`` (``red``, ``green``, ``blue``), source (3,)
    (mm) and unit direction (3,)."""

    name: str
    color: str
    source_mm: F64
    direction: F64


@dataclass(frozen=True)
class OpticalBench:
    """The optical set-up around the sample: the lasers, the beams' radius (mm), the screen, and the
    distance of a camera behind the screen (mm) that looks at it square on (the top camera)."""

    lasers: tuple[Laser, ...]
    radius_mm: float
    screen: Rect
    camera_distance_mm: float

    def camera_pose(self) -> tuple[F64, F64]:
        """The top camera's position (3,) (mm) and rotation (3, 3), columns its axes in the sample
        frame (x image right = screen ``u``, y image up = screen ``v``, z backwards = the screen
        normal): MuJoCo's ``cam_xmat`` convention."""
        n = self.screen.normal
        rot = np.column_stack([self.screen.u, self.screen.v, n])
        return np.asarray(self.screen.centre_mm + self.camera_distance_mm * n), rot

    def trace(self, patches: Sequence[Rect]) -> list[BeamTrace]:
        """Every beam's path over ``patches``."""
        return [trace_beam(b.source_mm, b.direction, self.radius_mm, patches, self.screen) for b in self.lasers]


@dataclass(frozen=True)
class ScreenFrame:
    """One image of the screen from the top camera: ``image`` (H, W, 3) RGB uint8, its capture time
    (s, monotonic), and on the twin the ground truth: each beam's spot in screen coordinates (2,)
    mm (NaN where its status is not ``hit``) and its trace status."""

    image: NDArray[np.uint8]
    t_s: float
    truth_spots_mm: F64 | None = None
    truth_status: tuple[str, ...] = ()
