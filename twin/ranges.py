"""The ranges a study sweeps, and random draws from them.

A study varies the field, the material, the magnet's pose and the perturbation of a sample over
the ranges a lab meets: B 0-0.5 T, E_PI 1.5-4 GPa, h_PI 5-12 um, the sample displaced in the
magnet by up to +-15 mm and +-30 deg, an added mass up to 0.5 mg on any beam, up to two cut
beams. :func:`random_setup` draws one such set-up (uniform in each range, seeded), the twin's
robustness checks settle random commands on it, and every command must end in a stable state.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.perturb import Perturbation
from metatwin.twin.statics.solver import floating_runs

__all__ = ["STUDY_RANGES", "Setup", "StudyRanges", "random_setup"]


@dataclass(frozen=True)
class StudyRanges:
    """Closed ranges (low, high) of the swept quantities, in the units of their names."""

    tesla: tuple[float, float] = (0.0, 0.5)
    young_gpa: tuple[float, float] = (1.5, 4.0)
    thickness_um: tuple[float, float] = (5.0, 12.0)
    shift_mm: tuple[float, float] = (-15.0, 15.0)
    turn_deg: tuple[float, float] = (-30.0, 30.0)
    mass_mg: tuple[float, float] = (0.0, 0.5)
    max_cuts: int = 2


STUDY_RANGES = StudyRanges()


@dataclass(frozen=True)
class Setup:
    """One drawn set-up: the sample with its material, its field (with the magnet's pose) and its
    perturbation."""

    sample: Sample
    field: FieldSpec
    perturbation: Perturbation

    def describe(self) -> str:
        f, p, pi = self.field, self.perturbation, self.sample.pi
        return (f"{self.sample.name}: B {f.tesla:.3f} T ({f.model}, dx {f.dx_mm:.1f} mm, dy {f.dy_mm:.1f} mm, "
                f"dtheta {f.dtheta_deg:.1f} deg), E {pi.young_gpa:.2f} GPa, h {pi.thickness_um:.2f} um, "
                f"mass {p.mass_mg:.3f} mg on {p.mass_beam or '-'}, cut {','.join(p.cut) or '-'}")


def random_setup(sample: Sample, rng: np.random.Generator, ranges: StudyRanges = STUDY_RANGES) -> Setup:
    """A set-up drawn uniformly from ``ranges``: half of the draws in the uniform field, half in
    the magnet's field at a random pose; a mass on a random beam in half of them; 0, 1 or 2 cut
    beams (distinct, never the loaded one, never all the beams at a node: that piece would fall
    away)."""

    def uniform(r: tuple[float, float]) -> float:
        return float(rng.uniform(*r))

    material = dataclasses.replace(sample.pi, young_gpa=uniform(ranges.young_gpa),
                                   thickness_um=uniform(ranges.thickness_um))
    drawn = dataclasses.replace(sample, pi=material)
    tesla = uniform(ranges.tesla)
    if rng.random() < 0.5:
        field = FieldSpec(tesla=tesla)
    else:
        field = FieldSpec(tesla=tesla, model="magnet", dx_mm=uniform(ranges.shift_mm),
                          dy_mm=uniform(ranges.shift_mm), dtheta_deg=uniform(ranges.turn_deg))
    names = [b.name for b in sample.beams]
    order = [names[i] for i in rng.permutation(len(names))]
    loaded = order[0] if rng.random() < 0.5 else ""
    n_cut = int(rng.integers(0, ranges.max_cuts + 1))
    cut = tuple(order[1:1 + n_cut])
    while cut:  # cuts that would detach a piece of the sample (a node with no intact beam) are redrawn
        try:
            floating_runs(sample, cut)
            break
        except ConfigError:
            cut = tuple(names[i] for i in rng.choice(len(names), n_cut, replace=False) if names[i] != loaded)
    pert = Perturbation(mass_mg=uniform(ranges.mass_mg) if loaded else 0.0, mass_beam=loaded, cut=cut)
    return Setup(drawn, field, pert)
