"""Perturbations that change the plant (never the model the model-driven loop uses).

A perturbation is a small composable value: an added mass hung on a beam, cut beams
(mechanically split at their middle and electrically open), and beams of another stiffness (a
damaged or reinforced segment: ``stiffness = ("row1.2:0.6",)``, its section 60% as stiff, its
resistance unchanged; :mod:`metatwin.twin.statics.stiffness`). A displaced/rotated sample in the
magnet is a field setting (:class:`metatwin.twin.actuation.field.FieldSpec` ``dx_mm, dy_mm, dtheta_deg``).

The paper quotes ~0.5 g for the external load, but 0.5 g weighs 4.9 mN while the Lorentz force on
one 4x4 beam at the 27.5 mA limit is ~0.016 mN (27.5 mA x 3.6 mm x 0.158 T): a freely hanging
0.5 g cannot be countered. Our default, 1.0 mg (9.8 uN, ~60 % of one beam's largest Lorentz
force), is a load the sample can carry and the loop can correct; the mass is a parameter.
"""

from __future__ import annotations

from dataclasses import dataclass

from metatwin.core.errors import ConfigError
from metatwin.twin.statics.stiffness import parse_stiffness

DEFAULT_MASS_MG = 1.0


@dataclass(frozen=True)
class Perturbation:
    """``mass_mg`` hung on beam ``mass_beam`` at arc fraction ``mass_at``; beams in ``cut`` open;
    ``stiffness``: ``BEAM:FACTOR`` entries, those beams' section stiffness times FACTOR."""

    mass_mg: float = 0.0
    mass_beam: str = ""
    mass_at: float = 0.5
    cut: tuple[str, ...] = ()
    stiffness: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.mass_mg >= 0.0:
            raise ConfigError(f"perturbation.mass_mg must be >= 0, got {self.mass_mg!r}")
        if self.mass_mg > 0.0 and not self.mass_beam:
            raise ConfigError("perturbation.mass_beam must name a beam (e.g. 'row1.2') when mass_mg > 0")
        if not 0.0 < self.mass_at < 1.0:
            raise ConfigError(f"perturbation.mass_at must be in (0, 1), got {self.mass_at!r}")
        parse_stiffness(self.stiffness)

    @property
    def point_masses(self) -> tuple[tuple[str, float, float], ...]:
        return ((self.mass_beam, self.mass_at, self.mass_mg),) if self.mass_mg > 0 else ()

    @property
    def stiffness_factors(self) -> tuple[tuple[str, float], ...]:
        """(beam name, factor) of every beam of another stiffness."""
        return parse_stiffness(self.stiffness)
