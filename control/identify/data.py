"""The measurements a fit compares the twin with: drives in the order the device saw them.

:class:`Drives` holds every measured evaluation: the volts applied (N, P), the node heights
measured (N, K, mm, from the device's 0 V state) and which were valid, whether the device was
reset to 0 V before it (``restart``: a run's controllers each start from 0 V), and which drives
are held out of the fit (they come last; the fitted twin predicts them afterwards); and, where the
time response was measured too, the first mode at the 0 V state. The twin
settles them in the same order, each from the state the last one left (the device's load path:
its shapes are not a function of the volts alone where the serpentines have several stable
states, docs/physics.md).

``zero``: what the heights are measured from: ``own``, the device's own 0 V state (a flat
frame taken on it: every fresh probe set); ``intact``, the intact sample's 0 V state (a run whose
mass or cut came after the reference, ``perturbation.after_reference``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

__all__ = ["Drives"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Drives:
    """Measured drives: ``volts_v`` (N, P), ``dz_mm`` (N, K), ``valid`` (N, K), ``restart`` (N,),
    ``heldout`` (N,: the last ones), ``zero`` (``own`` or ``intact``) and a ``source`` line; and,
    where the time response was measured, the first mode at the 0 V state (``first_mode_hz``,
    within ``first_mode_sigma_hz``, 1 sigma)."""

    volts_v: F64
    dz_mm: F64
    valid: NDArray[np.bool_]
    restart: NDArray[np.bool_]
    heldout: NDArray[np.bool_]
    zero: str = "own"
    source: str = ""
    first_mode_hz: float | None = None
    first_mode_sigma_hz: float = 0.1

    def __post_init__(self) -> None:
        n = len(self.volts_v)
        if self.dz_mm.shape[0] != n or self.valid.shape != self.dz_mm.shape or self.restart.shape != (n,) \
                or self.heldout.shape != (n,):
            raise ConfigError(f"drives: inconsistent shapes {self.volts_v.shape}, {self.dz_mm.shape}, "
                              f"{self.valid.shape}, {self.restart.shape}, {self.heldout.shape}")
        if self.zero not in ("own", "intact"):
            raise ConfigError(f"drives: zero must be 'own' or 'intact', got {self.zero!r}")
        h = np.flatnonzero(self.heldout)
        if h.size and not np.all(self.heldout[h[0]:]):
            raise ConfigError("drives: the held-out drives must come after the fitted ones")
        if not np.any(~self.heldout):
            raise ConfigError("drives: nothing to fit (every drive is held out)")
        if self.first_mode_hz is not None and not (self.first_mode_hz > 0 and self.first_mode_sigma_hz > 0):
            raise ConfigError(f"--f1-hz and --f1-sigma-hz must be > 0, got {self.first_mode_hz!r} and "
                              f"{self.first_mode_sigma_hz!r}")

    @property
    def n_fit(self) -> int:
        return int(np.sum(~self.heldout))

    @property
    def n_drives(self) -> int:
        return len(self.volts_v)
