"""A trivial plant: a Backend that records the voltages it receives and shows a still scene.

Used by the benchmark (to measure what the HIL path adds over a direct call) and by tests of the
HIL loop; the twin is the real plant. ``apply`` checks limits like every backend and returns the
volts unchanged (no quantisation of its own).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Frame, Limits, check_limits


class RecordingPlant:
    """``n_ports`` ports, ``current_matrix_ma_per_v`` (B, P) for the current check, frames of
    ``height`` x ``width`` px (grey, with the mean applied volts encoded in the brightness)."""

    def __init__(
        self,
        n_ports: int,
        current_matrix_ma_per_v: NDArray[np.float64],
        *,
        limits: Limits = Limits(),  # noqa: B008 (frozen dataclass)
        height: int = 48,
        width: int = 64,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._n_ports = n_ports
        self._limits = limits
        self.current_matrix = np.asarray(current_matrix_ma_per_v, dtype=float)
        self.shape = (height, width, 3)
        self._clock = clock
        self.volts = np.zeros(n_ports)
        self.history: list[NDArray[np.float64]] = []
        self.closed = False
        self.resets = 0

    @property
    def n_ports(self) -> int:
        return self._n_ports

    @property
    def limits(self) -> Limits:
        return self._limits

    def apply(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        v = check_limits(volts, self._limits, self.current_matrix, self._n_ports)
        self.volts = v.copy()
        self.history.append(v.copy())
        return v.copy()

    def capture(self) -> Frame:
        level = round(255 * float(np.mean(self.volts)) / max(self._limits.max_volts, 1e-9))
        image = np.full(self.shape, min(max(level, 0), 255), dtype=np.uint8)
        t = self._clock()
        return Frame(image, image.copy(), self.volts.copy(), t, t)

    def reset(self) -> None:
        self.volts = np.zeros(self._n_ports)
        self.resets += 1

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> RecordingPlant:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
