"""Magnetic field B(x) seen by the sample (tesla), uniform or from a magnet arrangement.

The paper's sample sits in a static in-plane field of 0.224 T along its diagonal. ``model =
"uniform"`` gives that field everywhere. ``model = "magnet"`` computes the field of two facing
block magnets (magpylib, exact analytical cuboid fields) placed on the diagonal axis on either side
of the sample, their polarisation scaled so that the centre sees exactly ``tesla``. A sample
displaced in the magnet by (dx, dy) and rotated by dtheta about z then sees the field it would
really see: weaker and turned, varying over its surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError


@dataclass(frozen=True)
class FieldSpec:
    """Field configuration. Angles in degrees, lengths in mm, field in tesla.

    ``angle_deg``: in-plane field direction in the magnet frame (45 = the sample diagonal).
    ``dx_mm, dy_mm, dtheta_deg``: pose of the sample in the magnet frame (0 = centred).
    ``gap_mm``: pole-face gap of the two magnets; ``magnet_mm``: their (length along the axis,
    width, height) in mm.
    """

    tesla: float = 0.224
    angle_deg: float = 45.0
    model: str = "uniform"
    dx_mm: float = 0.0
    dy_mm: float = 0.0
    dtheta_deg: float = 0.0
    gap_mm: float = 80.0
    magnet_mm: tuple[float, float, float] = (40.0, 100.0, 60.0)

    def __post_init__(self) -> None:
        if self.model not in ("uniform", "magnet"):
            raise ConfigError(f"field.model must be 'uniform' or 'magnet', got {self.model!r}")
        if not (math.isfinite(self.tesla) and abs(self.tesla) < 5.0):
            raise ConfigError(f"field.tesla must be a finite field below 5 T, got {self.tesla!r}")
        if not self.gap_mm > 0 or len(self.magnet_mm) != 3 or min(self.magnet_mm) <= 0:
            raise ConfigError("field.gap_mm and field.magnet_mm must be positive")


@lru_cache(maxsize=16)
def _magnets(spec: FieldSpec) -> tuple[object, float]:
    import magpylib as magpy

    length, width, height = spec.magnet_mm
    axis = np.array([math.cos(math.radians(spec.angle_deg)), math.sin(math.radians(spec.angle_deg)), 0.0])
    offset = spec.gap_mm / 2 + length / 2
    rot = _rotation_z(math.radians(spec.angle_deg))
    from scipy.spatial.transform import Rotation

    coll = magpy.Collection()
    for sign in (-1.0, 1.0):
        cub = magpy.magnet.Cuboid(
            polarization=(1.0, 0.0, 0.0),  # along the magnet's own x, turned onto the axis below
            dimension=(length * 1e-3, width * 1e-3, height * 1e-3),
            position=tuple(sign * offset * 1e-3 * axis),
            orientation=Rotation.from_matrix(rot),
        )
        coll.add(cub)
    b0 = np.asarray(coll.getB((0.0, 0.0, 0.0)))
    scale = spec.tesla / float(np.linalg.norm(b0))
    return coll, scale


def _rotation_z(theta: float) -> NDArray[np.float64]:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def field_at(spec: FieldSpec, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) field in tesla, in the SAMPLE frame, at (N, 3) points given in the sample frame (mm)."""
    pts = np.atleast_2d(np.asarray(points_mm, dtype=float))
    if spec.model == "uniform":
        ang = math.radians(spec.angle_deg - spec.dtheta_deg)
        b = spec.tesla * np.array([math.cos(ang), math.sin(ang), 0.0])
        return np.broadcast_to(b, pts.shape).copy()
    coll, scale = _magnets(spec)
    rot = _rotation_z(math.radians(spec.dtheta_deg))
    world = pts @ rot.T + np.array([spec.dx_mm, spec.dy_mm, 0.0])
    b_world = np.atleast_2d(np.asarray(coll.getB(world * 1e-3))) * scale  # type: ignore[attr-defined]
    return np.asarray(b_world @ rot)  # rotate the vectors back into the sample frame
