"""The rig's output stage: limits, the amplifier mapping and the PCA9685 chips, as one object.

:class:`Actuator` is what the Pi server drives. It checks a voltage command against the drive
limits and the calibration, quantises it to counts (never rounding outside a limit), writes every
chip and verifies the read-back; on any failure nothing new is written. It is a context manager
that leaves the safe state, and the safe state is also written when it is built.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Limits, check_limits
from metatwin.core.errors import LimitError
from metatwin.rig.amplifier import Amplifier, RigConfig
from metatwin.rig.pca9685 import I2CBus, PCA9685Array


def fit_counts(
    amp: Amplifier,
    counts: list[int],
    limits: Limits,
    current_matrix_ma_per_v: NDArray[np.float64],
    max_steps: int = 64,
) -> list[int]:
    """Nudge quantised ``counts`` by single counts until the quantised volts satisfy ``limits``.

    Rounding to the nearest count can cross a limit the command met exactly (4.0 V, or a beam
    at 27.5 mA). Each step moves one port by one count towards the inside of the violated limit.
    Raises :class:`LimitError` if ``max_steps`` steps do not suffice."""
    out = list(counts)
    p_n = amp.n_ports
    slopes = [1 if ch.volts[-1] > ch.volts[0] else -1 for ch in amp.channels[:p_n]]  # sign dV/dcount

    def step(p: int, volts_sign: int) -> bool:
        k = out[p] + volts_sign * slopes[p]
        ch = amp.channels[p]
        if not ch.counts[0] <= k <= ch.counts[-1]:
            return False
        out[p] = k
        return True

    for _ in range(max_steps):
        v = amp.to_volts(out)
        low = np.flatnonzero(v < limits.min_volts - 1e-12)
        high = np.flatnonzero(v > limits.max_volts + 1e-12)
        if low.size and step(int(low[0]), +1):
            continue
        if high.size and step(int(high[0]), -1):
            continue
        if low.size or high.size:
            break
        i_ma = current_matrix_ma_per_v @ v
        worst = int(np.argmax(np.abs(i_ma))) if i_ma.size else 0
        if not i_ma.size or abs(i_ma[worst]) <= limits.max_current_ma * (1 + 1e-9):
            return out
        sign = 1 if i_ma[worst] > 0 else -1
        row = current_matrix_ma_per_v[worst]
        moved = False
        for p in np.argsort(-np.abs(row)):
            if row[p] == 0:
                break
            # lower this beam's |current|: change V_p against sign * row[p]
            if step(int(p), -sign * (1 if row[p] > 0 else -1)):
                moved = True
                break
        if not moved:
            break
    raise LimitError("volts: no quantised command within the limits next to the one asked for")


class Actuator:
    """Limits + amplifier mapping + PCA9685 chips for ``n_ports`` ports on ``bus``.

    ``current_matrix_ma_per_v`` (B, P): beam currents per port volt (mA/V), from the sample's
    resistor network. Construction initialises the chips with the safe counts."""

    def __init__(
        self,
        bus: I2CBus,
        config: RigConfig,
        n_ports: int,
        limits: Limits,
        current_matrix_ma_per_v: NDArray[np.float64],
        *,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.amp = config.mapping(n_ports)
        self.limits = limits
        self.current_matrix = np.asarray(current_matrix_ma_per_v, dtype=float)
        if self.current_matrix.ndim != 2 or self.current_matrix.shape[1] != n_ports:
            raise LimitError(
                f"current matrix: expected shape (B, {n_ports}), got {self.current_matrix.shape}"
            )
        self.n_ports = n_ports
        self.safe_counts = list(self.amp.safe_counts)
        self.chips = PCA9685Array(bus, config.chips_for(n_ports), config.frequency_hz,
                                  initial_counts=self.safe_counts, invert=config.invert, sleep=sleep)
        self.counts = list(self.safe_counts)
        self.is_safe = True
        self._closed = False

    def plan(self, volts: NDArray[np.float64] | list[float]) -> list[int]:
        """Counts for every channel for ``volts`` (P,) (V), or :class:`LimitError`; writes nothing."""
        v = check_limits(np.asarray(volts, dtype=float), self.limits, self.current_matrix, self.n_ports)
        return fit_counts(self.amp, self.amp.to_counts(v), self.limits, self.current_matrix)

    def _write(self, counts: list[int]) -> None:
        # until the read-back confirms it, the chips' state is unknown: neither safe nor `counts`
        self.is_safe = False
        self.counts = []
        self.chips.write(counts)
        self.counts = list(counts)
        self.is_safe = counts == self.safe_counts

    def apply_counts(self, counts: list[int]) -> NDArray[np.float64]:
        """Write planned ``counts`` to the chips; return the port volts (P,) they give (V)."""
        self._write(list(counts))
        return self.amp.to_volts(counts)

    def apply(self, volts: NDArray[np.float64] | list[float]) -> NDArray[np.float64]:
        """Check, quantise and write ``volts`` (P,) (V); return the volts actually applied."""
        return self.apply_counts(self.plan(volts))

    def safe(self) -> NDArray[np.float64]:
        """Write the safe counts to every channel; return the safe port volts."""
        self._write(list(self.safe_counts))
        return self.amp.to_volts(self.safe_counts)

    def read_counts(self) -> list[int]:
        """Every channel's count as read back from the chips' registers."""
        return self.chips.read()

    def close(self) -> None:
        """Leave the safe state (idempotent)."""
        if not self._closed:
            self._closed = True
            self.safe()

    def __enter__(self) -> Actuator:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
