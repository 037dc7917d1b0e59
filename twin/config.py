"""One place that turns ``--sample`` and ``--set key=value`` into the twin's frozen values.

Keys are routed by prefix: ``field.*`` -> :class:`~metatwin.twin.actuation.field.FieldSpec`, ``camera.*``
-> :class:`~metatwin.twin.cameras.CameraSpec`, ``sim.*`` -> :class:`~metatwin.twin.mechanics.SimSpec`,
``perturbation.*`` -> :class:`~metatwin.twin.perturb.Perturbation`, everything else (``sample.*``,
``serpentine.*``, ``pi.*``, ``au.*``) -> the :class:`~metatwin.core.samples.Sample`.
"""

from __future__ import annotations

from dataclasses import dataclass

from metatwin.core.overrides import apply_overrides
from metatwin.core.samples import Sample, get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.cameras import CameraSpec, camera_for
from metatwin.twin.mechanics import SimSpec
from metatwin.twin.perturb import Perturbation

_ROUTED = ("field.", "camera.", "sim.", "perturbation.")


@dataclass(frozen=True)
class TwinConfig:
    sample: Sample
    field: FieldSpec
    camera: CameraSpec
    sim: SimSpec
    perturbation: Perturbation


def _strip(overrides: dict[str, str], prefix: str) -> dict[str, str]:
    return {k.removeprefix(prefix): v for k, v in overrides.items() if k.startswith(prefix)}


def twin_config(sample_name: str, overrides: dict[str, str]) -> TwinConfig:
    """Resolve a preset and its overrides; unknown keys raise ConfigError listing valid ones."""
    from metatwin.twin.mechanics import SimSpec

    sample = get_sample(sample_name)
    rest = {k: v for k, v in overrides.items() if not k.startswith(_ROUTED)}
    sample = apply_overrides(sample, rest, source="--set")
    fld = apply_overrides(FieldSpec(), _strip(overrides, "field."), source="--set field")
    sim = apply_overrides(SimSpec(), _strip(overrides, "sim."), source="--set sim")
    pert = apply_overrides(Perturbation(), _strip(overrides, "perturbation."), source="--set perturbation")
    return TwinConfig(sample, fld, camera_for(sample, overrides), sim, pert)
