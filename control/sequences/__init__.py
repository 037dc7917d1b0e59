"""Targets that are functions of time, and their planning and playback.

A sequence generator turns a sample and the frame times into node targets: ``frames(sample,
times_s, params) -> (T, K)`` node displacements (mm, node order), with its parameters in a frozen
``Params`` section (:func:`metatwin.control.config.parse_section`, keys
``sequence.params.<name>``). The generators are grounded in the physics they show:

- ``morph`` (:mod:`.morph`): a surface feature that grows, moves, splits in two and oscillates,
  with its velocity and acceleration written out (paper Fig. 1d);
- ``drip`` (:mod:`.drip`): the 2-D profile of a pendant drop on a nozzle, from the Young-Laplace
  equation up to the critical volume, then the pinch-off (Fig. 2a);
- ``impact`` (:mod:`.impact`): a drop hitting a solid, spreading, recoiling and oscillating by a
  published law of drop impact (Fig. 2b, c).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = ["GENERATORS", "generate", "generator_params"]

#: generator name -> the module that defines its ``Params`` and ``frames``
GENERATORS = {"morph": "metatwin.control.sequences.morph", "drip": "metatwin.control.sequences.drip",
              "impact": "metatwin.control.sequences.impact"}


def _module(name: str) -> Any:
    if name not in GENERATORS:
        raise ConfigError(f"sequence.generator: unknown '{name}'; allowed: {', '.join(GENERATORS)}")
    return importlib.import_module(GENERATORS[name])


def generator_params(name: str, table: Mapping[str, Any], source: str) -> Any:
    """The checked ``Params`` of generator ``name`` from a ``[sequence.params]`` table."""
    from metatwin.control.config import parse_section

    return parse_section(_module(name).Params, dict(table), source, "sequence.params")


def generate(name: str, sample: Sample, times_s: NDArray[np.float64], params: Any) -> NDArray[np.float64]:
    """(T, K) node targets (mm) of generator ``name`` at ``times_s`` (s)."""
    out = np.asarray(_module(name).frames(sample, np.asarray(times_s, dtype=float), params), dtype=float)
    if out.shape != (len(times_s), sample.n_nodes) or not np.all(np.isfinite(out)):
        raise ConfigError(f"sequence.generator '{name}' gave {out.shape} values for {len(times_s)} frames of "
                          f"{sample.n_nodes} nodes (or a non-finite one)")
    return out
