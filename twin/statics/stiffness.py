"""Per-beam stiffness factors: a damaged (or stiffer) beam segment in either mechanics model.

``perturbation.stiffness`` gives a factor ``s`` for named beam segments (``row1.2:0.6``: 60% of
the nominal stiffness). The factor scales the segment's whole section stiffness, its Young's and
shear moduli alike, so its bending, torsion and (practically inextensible) stretch stiffness all
scale by ``s``; its gold trace, and with it the resistor network, is unchanged. Because every
frame element of the segment scales by the same ``s``, the exact condensation scales with it:
each condensed piece's (or half-segment's) stiffness becomes ``s K``, its recovery of the
interior vertices from the end dofs ``T = -K_ii^-1 K_ib`` is unchanged, and the interior
deflections under the piece's own loads with its ends held (``K_ii^-1 f``) become ``1/s`` of
theirs. Applying the factor to the built model is therefore the same as building the segment
from a section ``s`` times as stiff, without a second condensation.

Pure numpy; the corotational model's module (JAX) is never imported here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

if TYPE_CHECKING:
    from metatwin.twin.statics.corot_solver import CorotModel
    from metatwin.twin.statics.solver import Reduced

__all__ = ["MAX_FACTOR", "beam_factors", "parse_stiffness", "scale_corot", "scale_superelements"]

F64 = NDArray[np.float64]

#: the largest factor accepted (a beam 100x as stiff as the ribbon is rigid for every load here)
MAX_FACTOR = 100.0


def parse_stiffness(entries: tuple[str, ...], source: str = "perturbation.stiffness") -> tuple[tuple[str, float], ...]:
    """``("row1.2:0.6", ...)`` -> ``(("row1.2", 0.6), ...)``; a factor must be in (0, MAX_FACTOR]
    and a beam named once (a beam with no stiffness at all is a cut: ``perturbation.cut``)."""
    out: list[tuple[str, float]] = []
    for entry in entries:
        name, sep, text = str(entry).rpartition(":")
        try:
            factor = float(text)
        except ValueError:
            factor = math.nan
        if not sep or not name.strip() or not (0.0 < factor <= MAX_FACTOR):
            raise ConfigError(f"{source}: got {entry!r}; allowed: BEAM:FACTOR with FACTOR in (0, {MAX_FACTOR:g}], "
                              "e.g. row1.2:0.6")
        if any(n == name.strip() for n, _ in out):
            raise ConfigError(f"{source}: beam '{name.strip()}' is given twice")
        out.append((name.strip(), factor))
    return tuple(out)


def beam_factors(sample: Sample, stiffness: tuple[tuple[str, float], ...]) -> dict[int, float]:
    """(beam name, factor) pairs -> {beam index: factor}, names checked against ``sample``."""
    index = {b.name: i for i, b in enumerate(sample.beams)}
    out: dict[int, float] = {}
    for name, factor in stiffness:
        if name not in index:
            raise ConfigError(f"perturbation.stiffness: no beam named '{name}' in sample {sample.name}")
        if not (0.0 < factor <= MAX_FACTOR):
            raise ConfigError(f"perturbation.stiffness: factor of {name} must be in (0, {MAX_FACTOR:g}], "
                              f"got {factor!r}")
        out[index[name]] = float(factor)
    return out


def _per_element(beam_of: NDArray[np.int64], factors: Mapping[int, float]) -> F64:
    s = np.ones(len(beam_of))
    for beam, factor in factors.items():
        s[beam_of == beam] = factor
    return s


def scale_corot(model: CorotModel, factors: Mapping[int, float]) -> CorotModel:
    """The corotational model with beam ``b``'s pieces ``factors[b]`` times as stiff (a new model
    with its own tangent cache; ``model`` is unchanged)."""
    if not factors:
        return model
    pcs = model.pieces
    s = _per_element(pcs.beam_of, factors)
    const = dict(pcs.const)
    const["k"] = pcs.const["k"] * s[:, None, None]
    v = pcs.vertices
    inv = (1.0 / s)[v.piece][:, None]
    vertices = dataclasses.replace(v, u_ma=v.u_ma * inv, u_c=v.u_c * inv)
    pieces = tuple(pc if s[i] == 1.0 else dataclasses.replace(pc, k=pc.k * s[i], u_ma=pc.u_ma / s[i], u_c=pc.u_c / s[i])
                   for i, pc in enumerate(pcs.pieces))
    new = dataclasses.replace(pcs, pieces=pieces, const=const, vertices=vertices)
    return dataclasses.replace(model, pieces=new, tangent={})


def scale_superelements(red: Reduced, factors: Mapping[int, float]) -> Reduced:
    """The superelement model with beam ``b``'s two halves ``factors[b]`` times as stiff."""
    if not factors:
        return red
    s = _per_element(red.beam_of, factors)
    halves: list[Any] = []
    for i, h in enumerate(red.halves):
        halves.append(h if s[i] == 1.0 else dataclasses.replace(
            h, k=h.k * s[i], recover_per_ma=h.recover_per_ma / s[i], recover_const=h.recover_const / s[i]))
    return dataclasses.replace(red, halves=tuple(halves), k=red.k * s[:, None, None])
