"""The ``[tracking]`` table of a scenario: a moving hand whose palm the sample learns (paper Fig. 5a).

Keys (defaults in :class:`TrackingConfig`):

- the hand: ``gestures`` (names of :data:`metatwin.twin.gestures.GESTURES`, in order; default all
  eight), ``rise_s``, ``hold_s``, ``release_s`` (each gesture rises from rest, holds, returns), and
  ``fps``, the rate at which the palm cameras capture the hand (one tracking frame per capture);
- the loop: ``controller`` (``broyden``: the Jacobian-update loop, warm from the last volts and the
  last Jacobian; ``experiment``: the paper's measured SLSQP, warm from the last volts),
  ``max_iterations`` (the cap of every frame after the first: the paper's 3), ``descent`` (the
  paper's target descent: a frame stops once ``f <= descent * f_start``, ``f_start`` its loss at
  the warm start), ``tolerance`` (a frame also stops once its max |e| is below this fraction of L;
  0 turns it off), ``response_ms`` (the device's response time, added to the lag where the
  backend settles in no time: the twin and HIL);
- the mapping palm -> sample: ``gain`` (sample mm per palm mm; 0: the pitch ratio, the sample's
  pitch over ``pitch_mm``), ``clip`` (targets clipped to +-clip L), ``pitch_mm`` (the palm
  markers' pitch a0, the paper's 15 mm);
- the palm's measurement: ``source`` (``vision``: the palm pair through the stereo pipeline;
  ``truth``: the twin's marker positions), ``calibration`` (the palm pair's calibration file; empty
  on the twin and HIL: the exact calibration of the twin's palm cameras), ``cameras`` (the rig's
  palm pair: ``LEFT,RIGHT`` device indices, video files or URLs, or a replay folder), ``dz_range_mm``
  and ``track_mm`` (the marker search along the palm normal, around the rest pose and around the
  last measurement), ``reference_frames`` (rest frames averaged into the palm's reference);
- ``[tracking.camera]``: overrides of the palm pair's :class:`~metatwin.twin.cameras.CameraSpec`
  on the twin (``tracking.camera.width_px = 640``); on the rig ``width_px``/``height_px`` are asked
  of the real cameras.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from metatwin.control.config import choice, number, parse_section
from metatwin.core.errors import ConfigError
from metatwin.twin.gestures import GESTURES

__all__ = ["CONTROLLERS", "Tracking", "TrackingConfig", "parse_tracking"]

CONTROLLERS = ("broyden", "experiment")
CAMERA_KEYS = ("width_px", "height_px", "fovy_deg", "angle_deg", "distance_mm", "azimuth_deg", "noise", "seed",
               "exposure", "full_well_e", "read_noise_e", "noise_corr_px", "blur_px", "k1", "k2")


@dataclass(frozen=True)
class TrackingConfig:
    """See the module doc for the keys."""

    gestures: tuple[str, ...] = tuple(GESTURES)
    rise_s: float = number(1.0, 0.05, 60.0, help="s")
    hold_s: float = number(0.5, 0.0, 60.0, help="s")
    release_s: float = number(1.0, 0.05, 60.0, help="s")
    fps: float = number(2.0, 0.05, 60.0, help="palm captures per second")
    controller: str = choice("broyden", CONTROLLERS)
    max_iterations: int = number(3, 1, 50)
    descent: float = number(0.08, 1e-6, 0.99)
    tolerance: float = number(0.005, 0.0, 0.5, help="fraction of L")
    response_ms: float = number(70.0, 0.0, 10_000.0, help="ms")
    gain: float = number(0.0, 0.0, 10.0, help="sample mm per palm mm (0: the pitch ratio)")
    clip: float = number(0.15, 0.001, 0.5, help="fraction of L")
    pitch_mm: float = number(15.0, 1.0, 100.0)
    source: str = choice("vision", ("vision", "truth"))
    calibration: str = ""
    cameras: str = ""
    dz_range_mm: float = number(15.0, 0.5, 100.0)
    track_mm: float = number(6.0, 0.1, 100.0)
    reference_frames: int = number(4, 1, 64)

    def __post_init__(self) -> None:
        if not self.gestures:
            raise ConfigError("key 'tracking.gestures' is empty; allowed: one or more of " + ", ".join(GESTURES))
        for g in self.gestures:
            if g not in GESTURES:
                raise ConfigError(f"key 'tracking.gestures' got '{g}'; allowed: {', '.join(GESTURES)}")

    def gain_for(self, sample_pitch_mm: float) -> float:
        """Sample mm per palm mm: ``gain``, or the pitch ratio ``sample_pitch_mm / pitch_mm``."""
        return self.gain if self.gain > 0 else sample_pitch_mm / self.pitch_mm


@dataclass(frozen=True)
class Tracking:
    """A checked ``[tracking]`` table: its settings and the palm pair's camera overrides."""

    config: TrackingConfig
    camera: tuple[tuple[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = dataclasses.asdict(self.config)
        out["camera"] = dict(self.camera)
        return out


def parse_tracking(table: Any, source: str, path: Path) -> Tracking:
    """The checked :class:`Tracking` of a scenario's ``[tracking]`` table (``path``: the scenario's
    file, for a relative calibration file or replay folder)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: 'tracking' must be a table, got {table!r}")
    camera = table.get("camera", {})
    if not isinstance(camera, dict):
        raise ConfigError(f"{source}: 'tracking.camera' must be a table, got {camera!r}")
    for key in camera:
        if key not in CAMERA_KEYS:
            raise ConfigError(f"{source}: unknown key 'tracking.camera.{key}'; allowed keys are: "
                              + ", ".join(f"tracking.camera.{k}" for k in CAMERA_KEYS))
    cfg = parse_section(TrackingConfig, {k: v for k, v in table.items() if k != "camera"}, source, "tracking")
    if cfg.calibration and not Path(cfg.calibration).is_absolute():
        cfg = dataclasses.replace(cfg, calibration=str(path.parent / cfg.calibration))
    return Tracking(cfg, tuple(sorted(camera.items())))
