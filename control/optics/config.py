"""The ``[optics]`` table of a scenario: lasers, screen, top camera, the loss and its loops.

Layout (lengths in mm, angles in degrees, sample frame: x along the rows, y along the columns, z
out of the sample towards the cameras)::

    [optics]
    node = "n1_1"              # the node held at u5_target_mm (default: the central node)
    u5_target_mm = -0.5        # its target displacement from the 0 V state
    u5_source = "vision"       # what the loops read u5 from: "vision" (the stereo pair),
                               # "model" (the linear model C: the paper's way), "truth" (twin)
    spots_source = "camera"    # the spots: "camera" (the top camera's image) or "truth" (twin)
    beam_radius_mm = 0.3       # both beams' radius
    w_optic = 1.0              # loss = w_optic d_spots + w_shape (u5 - u5*)^2  (per mm, per mm^2)
    w_shape = 20.0
    overlap_tol_mm = 0.1       # the constrained extremes: spots within this of each other
    stop_spot_mm = 0.05        # a loop stops at a point it chose with d below this ...
    stop_u5_mm = 0.03          # ... and |u5 - u5*| below this
    smooth_mm = 0.05           # SLSQP sees sqrt(d^2 + s^2) - s (the cone's tip rounded)
    controllers = ["model", "hybrid", "experiment", "broyden"]
    max_iterations = 15        # SLSQP Jacobians (hybrid, experiment)
    fd_step_v = 0.05           # their finite-difference step (V)
    broyden_evaluations = 25   # the Jacobian-update loop's budget
    trust_v = 0.5              # its trust region (V)
    extremes = true            # solve the highest and lowest u5 that overlap the spots
    model_step_v = 0.25        # central-difference step of the spot model G at mid-range (V)

    [optics.lasers.red]        # one table per beam (exactly two)
    color = "red"              # "red", "green", "blue": the channel the top camera sees it in
    patch = "n0_0"             # the patch it is aimed at, at rest ...
    offset_mm = [0.0, 0.0]     # ... this far from its centre, in the sample plane
    theta_x_deg = 60.0         # azimuth of its travel in the sample plane, from +x towards +y
    theta_z_deg = 25.0         # its angle from the sample normal (0: straight down)
    distance_mm = 80.0         # from the laser to its aim point

    [optics.screen]
    centre_mm = [0.0, 24.0, 35.0]
    facing = [0.0, 0.0, -1.0]  # from the screen towards the side the beams arrive on
    width_mm = 50.0
    height_mm = 40.0
    board_square_mm = 4.5      # the checkerboard laid on it (7 x 8 squares) to find its plane

    [optics.top_camera]        # behind the screen, looking at it along -facing
    distance_mm = 80.0         # from the screen's centre
    width_px = 800             # and the other keys of metatwin.twin.cameras.CameraSpec
    height_px = 600
    index = ""                 # the rig: device index, file or URL of the real camera
    calibration = ""           # the rig: its intrinsic calibration (OpenCV YAML: K, D)

:func:`parse_optics` checks every key and the geometry at rest (flat patches at the nodes): each
beam must hit its own patch and no other, the two must hit different patches, every reflected
beam must reach the screen from its front, the screen must not stand between a laser and the
sample nor in the stereo cameras' view. Any failure is one line naming the key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.config import choice, number, parse_section
from metatwin.core.board import BoardSpec
from metatwin.core.errors import ConfigError
from metatwin.core.optics import Rect, beam_direction, flat_patches, ray_rect, screen_rect, trace_beam
from metatwin.core.samples import Sample

__all__ = ["CONTROLLERS", "LaserConfig", "OpticsConfig", "ScreenConfig", "TopCameraConfig", "parse_optics"]

CONTROLLERS = ("model", "hybrid", "experiment", "broyden")
COLORS = ("red", "green", "blue")
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class OpticsSettings:
    """The scalar keys of ``[optics]`` (see the module doc)."""

    node: str = ""
    u5_target_mm: float = number(-0.5, -10.0, 10.0, help="mm")
    u5_source: str = choice("vision", ("vision", "model", "truth"))
    spots_source: str = choice("camera", ("camera", "truth"))
    beam_radius_mm: float = number(0.3, 0.01, 5.0, help="mm")
    w_optic: float = number(1.0, 0.0, 1e6, help="per mm")
    w_shape: float = number(20.0, 0.0, 1e6, help="per mm^2")
    overlap_tol_mm: float = number(0.1, 1e-4, 10.0, help="mm")
    stop_spot_mm: float = number(0.05, 0.0, 10.0, help="mm")
    stop_u5_mm: float = number(0.03, 0.0, 10.0, help="mm")
    smooth_mm: float = number(0.05, 0.0, 10.0, help="mm")
    controllers: tuple[str, ...] = CONTROLLERS
    max_iterations: int = number(15, 1, 1000)
    fd_step_v: float = number(0.05, 1e-4, 0.5, help="V")
    broyden_evaluations: int = number(25, 2, 10_000)
    trust_v: float = number(0.5, 0.01, 4.0, help="V")
    extremes: bool = True
    model_step_v: float = number(0.25, 0.001, 2.0, help="V")


@dataclass(frozen=True)
class LaserScalars:
    color: str = choice("red", COLORS)
    patch: str = ""
    theta_x_deg: float = number(90.0, -360.0, 360.0, help="deg")
    theta_z_deg: float = number(25.0, 0.0, 89.0, help="deg")
    distance_mm: float = number(80.0, 1.0, 10_000.0, help="mm")


@dataclass(frozen=True)
class LaserConfig:
    """One beam: its name (the table's key), colour, the patch it is aimed at and the aim's offset
    (mm), its incident angles (deg) and the laser's distance from the aim point (mm)."""

    name: str
    color: str
    patch: str
    offset_mm: tuple[float, float]
    theta_x_deg: float
    theta_z_deg: float
    distance_mm: float

    def direction(self) -> F64:
        """(3,) unit direction of the incoming beam."""
        return beam_direction(self.theta_x_deg, self.theta_z_deg)

    def aim_mm(self, sample: Sample) -> F64:
        """(3,) the point the beam is aimed at: on the flat sample plane z = 0."""
        x, y = sample.point_mm(self.patch)
        return np.array([x + self.offset_mm[0], y + self.offset_mm[1], 0.0])

    def source_mm(self, sample: Sample) -> F64:
        """(3,) the laser's position."""
        return np.asarray(self.aim_mm(sample) - self.distance_mm * self.direction())

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        del out["name"]
        out["offset_mm"] = list(self.offset_mm)
        return out


@dataclass(frozen=True)
class ScreenScalars:
    width_mm: float = number(50.0, 1.0, 10_000.0, help="mm")
    height_mm: float = number(40.0, 1.0, 10_000.0, help="mm")
    board_square_mm: float = number(4.5, 0.5, 100.0, help="mm")


@dataclass(frozen=True)
class ScreenConfig:
    """The paper screen: centre (mm), the direction it faces (towards the arriving beams), size (mm),
    and the checkerboard laid on it to find its plane: 7 x 8 squares of ``board_square_mm``."""

    centre_mm: tuple[float, float, float] = (0.0, 24.0, 35.0)
    facing: tuple[float, float, float] = (0.0, 0.0, -1.0)
    width_mm: float = 50.0
    height_mm: float = 40.0
    board_square_mm: float = 4.5

    def rect(self) -> Rect:
        return screen_rect(np.array(self.centre_mm), np.array(self.facing), self.width_mm, self.height_mm)

    def board(self) -> BoardSpec:
        """The screen's checkerboard (its 7-square side along the screen's width)."""
        return BoardSpec(7, 8, self.board_square_mm)

    def to_dict(self) -> dict[str, Any]:
        return {"centre_mm": list(self.centre_mm), "facing": list(self.facing), "width_mm": self.width_mm,
                "height_mm": self.height_mm, "board_square_mm": self.board_square_mm}


#: the keys of the top camera table that are not CameraSpec fields
_RIG_KEYS = ("index", "calibration")
#: CameraSpec fields that the top camera's pose fixes instead
_POSED = ("angle_deg", "azimuth_deg")


@dataclass(frozen=True)
class TopCameraConfig:
    """The top camera: ``camera`` the :class:`~metatwin.twin.cameras.CameraSpec` overrides (the
    twin's camera: image size, field of view, sensor; ``distance_mm`` from the screen's centre),
    and on the rig the real camera's ``index`` (device index, file or URL) and ``calibration``
    (its intrinsic calibration file)."""

    camera: tuple[tuple[str, Any], ...] = ()
    index: str = ""
    calibration: str = ""

    def spec(self) -> Any:
        """The twin's :class:`~metatwin.twin.cameras.CameraSpec` of the top camera."""
        from metatwin.twin.cameras import CameraSpec

        base = {"width_px": 800, "height_px": 600, "distance_mm": 80.0}
        base.update(dict(self.camera))
        return CameraSpec(**base)

    def to_dict(self) -> dict[str, Any]:
        return {**dict(self.camera), "index": self.index, "calibration": self.calibration}


@dataclass(frozen=True)
class OpticsConfig:
    """A checked ``[optics]`` table: the settings, the two lasers, the screen and the top camera."""

    settings: OpticsSettings
    lasers: tuple[LaserConfig, ...]
    screen: ScreenConfig
    top_camera: TopCameraConfig
    node: str

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self.settings)
        out["controllers"] = list(self.settings.controllers)
        out["node"] = self.node
        out["lasers"] = {b.name: b.to_dict() for b in self.lasers}
        out["screen"] = self.screen.to_dict()
        out["top_camera"] = self.top_camera.to_dict()
        return out

    @property
    def radius_mm(self) -> float:
        return self.settings.beam_radius_mm

    @property
    def shown(self) -> list[str]:
        """The recording's tabs: the loops, and the extremes when they are solved."""
        return [*self.settings.controllers, *(("highest", "lowest") if self.settings.extremes else ())]


def _vector(value: Any, n: int, source: str, key: str) -> tuple[float, ...]:
    ok = isinstance(value, list | tuple) and len(value) == n and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise ConfigError(f"{source}: key '{key}' got {value!r}; allowed: a list of {n} finite numbers")
    return tuple(float(v) for v in value)


def _table(raw: Any, source: str, key: str) -> dict[str, Any]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: '{key}' must be a table, got {raw!r}")
    return raw


def _parse_laser(name: str, table: Any, source: str, sample: Sample) -> LaserConfig:
    key = f"optics.lasers.{name}"
    t = dict(_table(table, source, key))
    offset = _vector(t.pop("offset_mm", [0.0, 0.0]), 2, source, f"{key}.offset_mm")
    for angle in ("theta_x_deg", "theta_z_deg"):
        if angle in t and isinstance(t[angle], float) and not math.isfinite(t[angle]):
            raise ConfigError(f"{source}: key '{key}.{angle}' got {t[angle]!r}; allowed: a finite angle in degrees")
    sc = parse_section(LaserScalars, t, source, key)
    if sc.patch not in sample.node_names:
        raise ConfigError(f"{source}: key '{key}.patch' got {sc.patch!r}; allowed: a node of sample {sample.name} "
                          f"({sample.node_names[0]}..{sample.node_names[-1]})")
    return LaserConfig(name, sc.color, sc.patch, (offset[0], offset[1]), sc.theta_x_deg, sc.theta_z_deg,
                       sc.distance_mm)


def _parse_screen(table: Any, source: str) -> ScreenConfig:
    t = dict(_table(table, source, "optics.screen"))
    centre = _vector(t.pop("centre_mm", [0.0, 24.0, 35.0]), 3, source, "optics.screen.centre_mm")
    facing = _vector(t.pop("facing", [0.0, 0.0, -1.0]), 3, source, "optics.screen.facing")
    if math.hypot(*facing) < 1e-9:
        raise ConfigError(f"{source}: key 'optics.screen.facing' got {list(facing)}; allowed: a non-zero direction")
    sc = parse_section(ScreenScalars, t, source, "optics.screen")
    cfg = ScreenConfig((centre[0], centre[1], centre[2]), (facing[0], facing[1], facing[2]), sc.width_mm,
                       sc.height_mm, sc.board_square_mm)
    b = cfg.board()
    if b.squares_x * b.square_mm + 2 * b.margin_mm > sc.width_mm or b.squares_y * b.square_mm + 2 * b.margin_mm > \
            sc.height_mm:
        raise ConfigError(f"{source}: key 'optics.screen.board_square_mm' got {sc.board_square_mm}; allowed: a "
                          f"7 x 8 board that fits the {sc.width_mm:g} x {sc.height_mm:g} mm screen")
    return cfg


def _parse_top_camera(table: Any, source: str) -> TopCameraConfig:
    t = dict(_table(table, source, "optics.top_camera"))
    index = t.pop("index", "")
    calibration = t.pop("calibration", "")
    if not isinstance(index, int | str) or isinstance(index, bool):
        raise ConfigError(f"{source}: key 'optics.top_camera.index' got {index!r}; allowed: a device index, "
                          "file or URL")
    if not isinstance(calibration, str):
        raise ConfigError(f"{source}: key 'optics.top_camera.calibration' got {calibration!r}; allowed: a path")
    for k in _POSED:
        if k in t:
            raise ConfigError(f"{source}: key 'optics.top_camera.{k}' is set; allowed: none (the top camera looks "
                              "at the screen square on)")
    cfg = TopCameraConfig(tuple(sorted(t.items())), str(index), calibration)
    try:
        cfg.spec()
    except TypeError as exc:
        raise ConfigError(f"{source}: optics.top_camera: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{source}: optics.top_camera: {exc}") from None
    return cfg


def parse_optics(table: Any, source: str, sample: Sample, stereo_camera: Any | None = None) -> OpticsConfig:
    """The checked :class:`OpticsConfig` of a scenario's ``[optics]`` table (see the module doc);
    ``stereo_camera``: the twin's stereo :class:`~metatwin.twin.cameras.CameraSpec`, whose views
    the screen must stay out of (None: not checked)."""
    t = dict(_table(table, source, "optics"))
    lasers_raw = _table(t.pop("lasers", {}), source, "optics.lasers")
    screen = _parse_screen(t.pop("screen", {}), source)
    top = _parse_top_camera(t.pop("top_camera", {}), source)
    settings = parse_section(OpticsSettings, t, source, "optics")
    for c in settings.controllers:
        if c not in CONTROLLERS:
            raise ConfigError(f"{source}: key 'optics.controllers' got '{c}'; allowed: {', '.join(CONTROLLERS)}")
    if not sample.sample.patch_mm > 0:
        raise ConfigError(f"{source}: key 'sample' got '{sample.name}'; allowed with [optics]: a sample with node "
                          "patches (sample.patch_mm > 0, e.g. 3x3-optical)")
    node = settings.node or sample.node_names[(sample.n_rows // 2) * sample.n_cols + sample.n_cols // 2]
    if node not in sample.node_names:
        raise ConfigError(f"{source}: key 'optics.node' got {node!r}; allowed: a node of sample {sample.name}")
    if len(lasers_raw) != 2:
        raise ConfigError(f"{source}: key 'optics.lasers' has {len(lasers_raw)} beams; allowed: exactly two "
                          "tables [optics.lasers.<name>]")
    lasers = tuple(_parse_laser(name, tab, source, sample) for name, tab in lasers_raw.items())
    cfg = OpticsConfig(dataclasses.replace(settings, node=node), lasers, screen, top, node)
    check_geometry(cfg, sample, source, stereo_camera)
    return cfg


def check_geometry(cfg: OpticsConfig, sample: Sample, source: str, stereo_camera: Any | None = None) -> None:
    """Refuse (one line naming the key) a set-up that cannot work with the sample at rest (flat)."""
    patches = flat_patches(sample.node_xy_mm, sample.sample.patch_mm)
    screen = cfg.screen.rect()
    hit_patches = []
    for beam in cfg.lasers:
        key = f"optics.lasers.{beam.name}"
        src, d = beam.source_mm(sample), beam.direction()
        if src[2] <= 0:
            raise ConfigError(f"{source}: key '{key}.distance_mm': the laser sits at z = {src[2]:.3g} mm; allowed: "
                              "above the sample")
        tr = trace_beam(src, d, cfg.radius_mm, patches, screen)
        if tr.status == "miss":
            raise ConfigError(f"{source}: key '{key}.offset_mm': the beam misses the sample at rest; allowed: an "
                              f"aim inside patch {beam.patch} (half side {sample.sample.patch_mm / 2:g} mm)")
        if tr.status == "multiple":
            raise ConfigError(f"{source}: key '{key}.theta_z_deg': the beam crosses two patches at rest; allowed: "
                              "a steeper beam")
        if sample.node_names[tr.patch] != beam.patch:
            raise ConfigError(f"{source}: key '{key}.patch': the beam hits {sample.node_names[tr.patch]} first, "
                              f"not {beam.patch}; allowed: an aim it reaches unobstructed")
        if tr.status == "off screen":
            side = ray_rect(tr.hit_mm, -tr.reflected, screen)
            why = "the screen is behind the patch" if side is not None else "the reflected beam misses the screen"
            raise ConfigError(f"{source}: key 'optics.screen.centre_mm': {why} for beam {beam.name} at rest; "
                              "allowed: a screen in front of the reflected beams")
        if float(tr.reflected @ screen.normal) <= 0:
            raise ConfigError(f"{source}: key 'optics.screen.facing': beam {beam.name} reaches the screen from "
                              "its back; allowed: a screen facing the sample")
        if ray_rect(src, d, screen) is not None and ray_rect(src, d, screen)[0] < float(
                np.linalg.norm(tr.hit_mm - src)):
            raise ConfigError(f"{source}: key 'optics.screen.centre_mm': the screen stands between laser "
                              f"{beam.name} and the sample (the laser is behind the screen); allowed: a screen "
                              "clear of the incoming beams")
        hit_patches.append(tr.patch)
    if hit_patches[0] == hit_patches[1]:
        raise ConfigError(f"{source}: key 'optics.lasers.{cfg.lasers[1].name}.patch': both beams hit "
                          f"{sample.node_names[hit_patches[0]]}; allowed: two different patches")
    if cfg.lasers[0].color == cfg.lasers[1].color:
        raise ConfigError(f"{source}: key 'optics.lasers.{cfg.lasers[1].name}.color': both beams are "
                          f"{cfg.lasers[0].color}; allowed: two colours the top camera tells apart")
    if stereo_camera is not None:
        _check_stereo_view(screen, stereo_camera, source)


def _check_stereo_view(screen: Rect, camera: Any, source: str) -> None:
    """Refuse a screen that any point of lies inside either stereo camera's view."""
    from metatwin.twin.cameras import CAMERA_NAMES, camera_pose

    s = np.linspace(-1.0, 1.0, 21)
    a, b = np.meshgrid(s * screen.half_u_mm, s * screen.half_v_mm)
    pts = screen.centre_mm + a.reshape(-1, 1) * screen.u + b.reshape(-1, 1) * screen.v
    w, h = camera.image_size
    f = camera.fx_px()
    for name in CAMERA_NAMES:
        pos, rot = camera_pose(camera, name)
        rel = (pts - pos) @ rot  # camera axes: x right, y up, z backwards
        depth = -rel[:, 2]
        ahead = depth > 1e-9
        u = f * rel[ahead, 0] / depth[ahead]
        v = f * rel[ahead, 1] / depth[ahead]
        if np.any((np.abs(u) < w / 2) & (np.abs(v) < h / 2)):
            raise ConfigError(f"{source}: key 'optics.screen.centre_mm': the screen is in the {name} stereo "
                              "camera's view; allowed: a screen outside both stereo views")
