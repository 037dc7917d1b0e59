"""The twin's two virtual stereo cameras: geometry and sensor model as one frozen, checked value.

The pair looks down at the sample from symmetric angles (paper, Methods "3D imaging"): camera
``left`` sits at ``-x`` and camera ``right`` at ``+x`` of the sample centre (both rotated by
``azimuth_deg`` about the sample normal), each tilted by ``angle_deg`` from the normal and placed at
``distance_mm`` from the sample centre, aimed at it. Image right is sample ``+x`` and image up is
sample ``+y`` (the convention the node ordering of :mod:`metatwin.control.vision` relies on).

The sensor model turns an ideal render into an honest webcam frame, all seeded: optional radial
lens distortion (``k1``, ``k2`` on normalised coordinates), optical blur (Gaussian, px), exposure
(fraction of full well reached by a white surface), shot noise (Poisson, Gaussian approximation,
from ``full_well_e`` electrons at full scale) and read noise (electrons), spatially correlated by
the demosaicing filter (``noise_corr_px``), quantised to 8 bits. ``noise="off"`` renders the ideal
pinhole image unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

if TYPE_CHECKING:
    from metatwin.core.samples import Sample

NOISE_MODELS = ("default", "off")
CAMERA_NAMES = ("left", "right")
#: the second stereo rig's cameras, in the hand's scene (:mod:`metatwin.twin.hand`), posed as
#: ``left``/``right`` by :func:`camera_pose` about the palm's centre
PALM_CAMERA_NAMES = ("palm_left", "palm_right")


@dataclass(frozen=True)
class CameraSpec:
    """Stereo geometry (mm, degrees), image size (px) and sensor noise model of the twin cameras."""

    width_px: int = 1280
    height_px: int = 720
    fovy_deg: float = 30.0
    angle_deg: float = 15.0
    distance_mm: float = 57.0
    azimuth_deg: float = 0.0
    noise: str = "default"
    seed: int = 0
    exposure: float = 0.55
    full_well_e: float = 300.0
    read_noise_e: float = 8.0
    noise_corr_px: float = 1.0
    blur_px: float = 1.2
    k1: float = 0.0
    k2: float = 0.0

    def __post_init__(self) -> None:
        if self.width_px < 16 or self.height_px < 16:
            raise ConfigError(
                f"camera.width_px/height_px must be >= 16, got {self.width_px}x{self.height_px}"
            )
        if not 1.0 <= self.fovy_deg <= 120.0:
            raise ConfigError(f"camera.fovy_deg must be in [1, 120], got {self.fovy_deg!r}")
        if not 0.0 < self.angle_deg < 60.0:
            raise ConfigError(f"camera.angle_deg must be in (0, 60), got {self.angle_deg!r}")
        if not self.distance_mm > 0:
            raise ConfigError(f"camera.distance_mm must be > 0, got {self.distance_mm!r}")
        if self.noise not in NOISE_MODELS:
            raise ConfigError(
                f"camera.noise must be one of {', '.join(NOISE_MODELS)}, got {self.noise!r}"
            )
        for key in ("exposure", "full_well_e"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"camera.{key} must be > 0, got {getattr(self, key)!r}")
        for key in ("read_noise_e", "noise_corr_px", "blur_px"):
            if not getattr(self, key) >= 0:
                raise ConfigError(f"camera.{key} must be >= 0, got {getattr(self, key)!r}")

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in px, OpenCV order."""
        return (self.width_px, self.height_px)

    @property
    def clean(self) -> bool:
        """True when frames are the ideal renders (``noise="off"``)."""
        return self.noise == "off"

    @property
    def baseline_mm(self) -> float:
        """Distance between the two camera centres (mm)."""
        return 2.0 * self.distance_mm * math.sin(math.radians(self.angle_deg))

    def fx_px(self) -> float:
        """Ideal pinhole focal length (px) of MuJoCo's camera: (h/2)/tan(fovy/2)."""
        return (self.height_px / 2.0) / math.tan(math.radians(self.fovy_deg) / 2.0)


def camera_pose(spec: CameraSpec, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World position (3,) in mm and rotation (3, 3) of camera ``name`` ('left' or 'right').

    The rotation's columns are the MuJoCo camera axes in world coordinates (x: image right,
    y: image up, z: pointing away from the scene), i.e. MuJoCo's ``cam_xmat``.
    """
    if name not in CAMERA_NAMES:
        raise ConfigError(f"camera name must be one of {', '.join(CAMERA_NAMES)}, got {name!r}")
    sign = -1.0 if name == "left" else 1.0
    a = math.radians(spec.angle_deg) * sign
    az = math.radians(spec.azimuth_deg)
    rz = np.array([[math.cos(az), -math.sin(az), 0.0], [math.sin(az), math.cos(az), 0.0], [0, 0, 1]])
    z_axis = np.array([math.sin(a), 0.0, math.cos(a)])
    x_axis = np.array([math.cos(a), 0.0, -math.sin(a)])
    y_axis = np.cross(z_axis, x_axis)
    rot = rz @ np.column_stack([x_axis, y_axis, z_axis])
    return rz @ (z_axis * spec.distance_mm), rot


def default_camera(sample: Sample) -> CameraSpec:
    """Sensible default for a sample: the view height at the sample plane is 1.7x the larger of
    the sample size and the calibration board's extent, so the whole sample, ±5 mm of motion and
    the posed board stay in both views."""
    extent_mm = 1.7 * max(sample.sample.length_mm, sample.sample.width_mm, 18.0)
    spec = CameraSpec()
    distance = extent_mm / (2.0 * math.tan(math.radians(spec.fovy_deg) / 2.0))
    return replace(spec, distance_mm=round(distance, 2))


def camera_for_extent(extent_mm: float) -> CameraSpec:
    """The default pair for a scene whose region of interest spans ``extent_mm`` (mm): placed so
    that the view height at that plane is 1.7x the extent (as :func:`default_camera`)."""
    if not extent_mm > 0:
        raise ConfigError(f"camera: the view's extent must be > 0 mm, got {extent_mm!r}")
    spec = CameraSpec()
    distance = 1.7 * extent_mm / (2.0 * math.tan(math.radians(spec.fovy_deg) / 2.0))
    return replace(spec, distance_mm=round(distance, 2))


def camera_for(sample: Sample, overrides: dict[str, str]) -> CameraSpec:
    """The default camera of ``sample`` with ``camera.*`` overrides applied.

    Keys without the ``camera.`` prefix are ignored (they belong to other parts of the config);
    an unknown ``camera.<field>`` raises :class:`ConfigError` listing the valid fields.
    """
    from metatwin.core.overrides import apply_overrides

    mine = {k.removeprefix("camera."): v for k, v in overrides.items() if k.startswith("camera.")}
    return apply_overrides(default_camera(sample), mine, source="--set camera")
