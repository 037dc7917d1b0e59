"""The twin parameters a fit can identify, named by their scenario keys, and how each enters the twin.

A fit key is a scenario key (``field.tesla``, ``pi.young_gpa``, ``field.dx_mm``, ...), a beam's
stiffness factor ``perturbation.stiffness.<beam>`` (``perturbation.stiffness.*``: every intact
beam), or the stereo rig's scale ``measurement.scale`` (the measured heights are ``scale`` times
the true ones: a calibration whose length scale is off; not a twin parameter). Each key has:

- a **scale**: ``log`` for positive quantities (the fit moves ``ln p``: a field, a modulus, a
  factor; their sensitivities are relative), ``lin`` for the pose and the mass;
- **bounds** (in the key's units) the fit stays inside;
- a **resolution**, in the fit's units (relative for ``log`` keys: 0.02 is 2%; absolute for
  ``lin`` keys): what "fixed by the data" means for it. A parameter whose 95% confidence
  half-width is within its resolution is identified; one whose is not is reported with the
  combination the data fix instead (:mod:`metatwin.control.identify.analysis`).
- a **kind**, how the corotational twin takes a new value (:mod:`metatwin.twin.sensitivity`):
  ``tesla`` (the Lorentz loads scale), ``young`` and ``stiffness`` (the pieces' stiffness
  scales), ``mass`` (gravity's loads grow), ``geometry`` (the field's direction or the pose: the
  Lorentz loads are recomputed), ``rebuild`` (a section or density: the model is built anew),
  ``measurement`` (the measured heights scale).

:class:`TwinSetup` is the twin the fit moves: sample, field, perturbation and model settings, as
the scenario's plant twin has them; :func:`with_values` puts fitted values into it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from metatwin.core.errors import ConfigError
from metatwin.core.overrides import apply_overrides
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.mechanics import SimSpec
from metatwin.twin.perturb import Perturbation
from metatwin.twin.statics.stiffness import parse_stiffness

__all__ = ["KEY_SPECS", "STIFFNESS_PREFIX", "FitKey", "TwinSetup", "nominal_value", "parse_fit", "with_values"]

STIFFNESS_PREFIX = "perturbation.stiffness."


@dataclass(frozen=True)
class FitKey:
    """One fitted parameter: its scenario ``key``, ``scale`` (``log``/``lin``), bounds
    ``lower``..``upper`` (the key's units), ``resolution`` (fit units), ``unit`` and ``kind``."""

    key: str
    scale: str
    lower: float
    upper: float
    resolution: float
    unit: str
    kind: str

    @property
    def beam(self) -> str:
        """The beam of a stiffness factor (else "")."""
        return self.key.removeprefix(STIFFNESS_PREFIX) if self.kind == "stiffness" else ""

    def to_fit(self, value: float) -> float:
        """The key's value in fit units (``ln`` of it for a ``log`` key)."""
        return math.log(value) if self.scale == "log" else float(value)

    def from_fit(self, u: float) -> float:
        return math.exp(u) if self.scale == "log" else float(u)


#: key -> (scale, lower, upper, resolution, unit, kind)
KEY_SPECS: dict[str, tuple[str, float, float, float, str, str]] = {
    "field.tesla": ("log", 0.005, 2.0, 0.02, "T", "tesla"),
    "field.angle_deg": ("lin", -360.0, 360.0, 1.0, "deg", "geometry"),
    "field.dx_mm": ("lin", -50.0, 50.0, 0.5, "mm", "geometry"),
    "field.dy_mm": ("lin", -50.0, 50.0, 0.5, "mm", "geometry"),
    "field.dtheta_deg": ("lin", -180.0, 180.0, 1.0, "deg", "geometry"),
    "pi.young_gpa": ("log", 0.1, 50.0, 0.02, "GPa", "young"),
    "pi.thickness_um": ("log", 1.0, 50.0, 0.02, "um", "rebuild"),
    "pi.width_um": ("log", 20.0, 1000.0, 0.02, "um", "rebuild"),
    "pi.density_g_cm3": ("log", 0.1, 30.0, 0.05, "g/cm3", "rebuild"),
    "perturbation.mass_mg": ("lin", 0.0, 1000.0, 0.02, "mg", "mass"),
    "measurement.scale": ("log", 0.5, 2.0, 0.02, "", "measurement"),
}
_STIFFNESS_SPEC = ("log", 0.01, 100.0, 0.1, "", "stiffness")


def _allowed() -> str:
    return ", ".join([*KEY_SPECS, f"{STIFFNESS_PREFIX}<beam>", f"{STIFFNESS_PREFIX}*"])


def parse_fit(text: str | Sequence[str], sample: Sample, cut: tuple[str, ...] = (),
              resolution: Mapping[str, float] | None = None, source: str = "--fit") -> tuple[FitKey, ...]:
    """``--fit KEY,...`` -> the fit keys, in order, each once; ``perturbation.stiffness.*`` is
    every beam of ``sample`` not in ``cut``. ``resolution`` overrides keys' resolutions."""
    items = [t.strip() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    if not items:
        raise ConfigError(f"{source}: no parameter named; allowed: {_allowed()}")
    beams = [b.name for b in sample.beams]
    keys: list[str] = []
    for item in items:
        if item == f"{STIFFNESS_PREFIX}*":
            keys += [f"{STIFFNESS_PREFIX}{b}" for b in beams if b not in cut]
        elif item.startswith(STIFFNESS_PREFIX):
            beam = item.removeprefix(STIFFNESS_PREFIX)
            if beam not in beams:
                raise ConfigError(f"{source}: '{item}' names no beam of sample {sample.name}; allowed: "
                                  f"{STIFFNESS_PREFIX}<beam> with a beam row<r>.<k> or col<c>.<k>, or "
                                  f"{STIFFNESS_PREFIX}*")
            if beam in cut:
                raise ConfigError(f"{source}: beam {beam} is cut; a cut beam has no stiffness to fit")
            keys.append(item)
        elif item in KEY_SPECS:
            keys.append(item)
        else:
            raise ConfigError(f"{source}: unknown parameter '{item}'; allowed: {_allowed()}")
    out: list[FitKey] = []
    res = dict(resolution or {})
    for key in dict.fromkeys(keys):
        scale, lo, hi, r, unit, kind = KEY_SPECS.get(key, _STIFFNESS_SPEC)
        r = float(res.get(key, res.get(f"{STIFFNESS_PREFIX}*", r) if kind == "stiffness" else r))
        if not r > 0:
            raise ConfigError(f"--resolution: {key} must be > 0, got {r!r}")
        out.append(FitKey(key, scale, lo, hi, r, unit, kind))
    for key in res:
        if key not in {k.key for k in out} and key != f"{STIFFNESS_PREFIX}*":
            raise ConfigError(f"--resolution: '{key}' is not fitted; fitted: {', '.join(k.key for k in out)}")
    return tuple(out)


@dataclass(frozen=True)
class TwinSetup:
    """A twin the fit moves: ``sample`` (its materials), ``field`` (with the pose), the
    ``perturbation`` (mass, cut, stiffness factors) and the model settings ``sim``; plus the stereo
    rig's ``scale`` (measured = scale x true heights)."""

    sample: Sample
    field: FieldSpec
    perturbation: Perturbation
    sim: SimSpec
    scale: float = 1.0

    def intact(self) -> TwinSetup:
        """The same sample before the perturbation: no mass, no cut, every beam as built."""
        return dataclasses.replace(self, perturbation=Perturbation())

    def factors(self) -> dict[str, float]:
        """Beam stiffness factors by beam name (beams not named: 1)."""
        return dict(self.perturbation.stiffness_factors)


def nominal_value(setup: TwinSetup, key: FitKey) -> float:
    """The value ``key`` has in ``setup``."""
    if key.kind == "stiffness":
        return setup.factors().get(key.beam, 1.0)
    if key.kind == "measurement":
        return setup.scale
    section, _, leaf = key.key.partition(".")
    if section == "field":
        return float(getattr(setup.field, leaf))
    if section == "perturbation":
        return float(getattr(setup.perturbation, leaf))
    return float(getattr(getattr(setup.sample, section), leaf))


def with_values(setup: TwinSetup, values: Mapping[str, float]) -> TwinSetup:
    """``setup`` with the fit keys' ``values`` (key -> value in the key's units)."""
    field_changes: dict[str, float] = {}
    sample_changes: dict[str, float] = {}
    pert = setup.perturbation
    factors = setup.factors()
    scale = setup.scale
    for key, value in values.items():
        v = float(value)
        if key.startswith(STIFFNESS_PREFIX):
            factors[key.removeprefix(STIFFNESS_PREFIX)] = v
        elif key == "measurement.scale":
            scale = v
        elif key.startswith("field."):
            field_changes[key.removeprefix("field.")] = v
        elif key == "perturbation.mass_mg":
            if v > 0 and not pert.mass_beam:
                raise ConfigError("--fit perturbation.mass_mg needs the beam it hangs on: "
                                  "--set perturbation.mass_beam=...")
            pert = dataclasses.replace(pert, mass_mg=max(v, 0.0))
        else:
            sample_changes[key] = v
    if factors != setup.factors():
        entries = tuple(f"{b}:{f!r}" for b, f in factors.items())
        parse_stiffness(entries)
        pert = dataclasses.replace(pert, stiffness=entries)
    fld = dataclasses.replace(setup.field, **field_changes) if field_changes else setup.field
    smp = apply_overrides(setup.sample, sample_changes, source="fit") if sample_changes else setup.sample
    return TwinSetup(smp, fld, pert, setup.sim, scale)
