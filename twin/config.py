"""One place that turns ``--sample`` and ``--set key=value`` into the twin's frozen values.

Keys are routed by prefix: ``field.*`` -> :class:`~twin.actuation.field.FieldSpec`, ``camera.*``
-> :class:`~twin.cameras.CameraSpec`, ``sim.*`` -> :class:`~twin.backend.SimSpec`,
``perturbation.*`` -> :class:`~twin.perturb.Perturbation`, everything else (``sample.*``,
``serpentine.*``, ``pi.*``, ``au.*``) -> the :class:`~twin.samples.Sample`.
"""

from __future__ import annotations

from dataclasses import dataclass

from twin.actuation.field import FieldSpec
from twin.cameras import CameraSpec, camera_for
from twin.overrides import apply_overrides
from twin.perturb import Perturbation
from twin.samples import Sample, get_sample

_ROUTED = ("field.", "camera.", "sim.", "perturbation.")


@dataclass(frozen=True)
class TwinConfig:
    sample: Sample
    field: FieldSpec
    camera: CameraSpec
    sim: object  # twin.backend.SimSpec (imported lazily: it pulls in mujoco)
    perturbation: Perturbation


def _strip(overrides: dict[str, str], prefix: str) -> dict[str, str]:
    return {k.removeprefix(prefix): v for k, v in overrides.items() if k.startswith(prefix)}


def twin_config(sample_name: str, overrides: dict[str, str]) -> TwinConfig:
    """Resolve a preset and its overrides; unknown keys raise ConfigError listing valid ones."""
    from twin.backend import SimSpec

    sample = get_sample(sample_name)
    rest = {k: v for k, v in overrides.items() if not k.startswith(_ROUTED)}
    sample = apply_overrides(sample, rest, source="--set")
    fld = apply_overrides(FieldSpec(), _strip(overrides, "field."), source="--set field")
    sim = apply_overrides(SimSpec(), _strip(overrides, "sim."), source="--set sim")
    pert = apply_overrides(Perturbation(), _strip(overrides, "perturbation."), source="--set perturbation")
    return TwinConfig(sample, fld, camera_for(sample, overrides), sim, pert)
