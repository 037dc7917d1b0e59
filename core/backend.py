"""The contract between the closed loops and a device: the twin, the HIL twin or the real rig.

A backend applies a port-voltage vector (checked against its limits before anything moves), waits
until the surface has settled, captures a stereo frame, resets, and closes into the safe state.
The loops never know which backend they drive. A twin frame may carry ground truth that only the
error report reads. A sequence plays on a :class:`Clocked` backend (the device's own clock: the
twin, HIL) or a :class:`Streamed` one (the wall clock: the rig).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import LimitError


@dataclass(frozen=True)
class Limits:
    """Drive limits: every port in ``[min_volts, max_volts]`` (V), every beam below
    ``max_current_ma`` (mA)."""

    min_volts: float = 0.0
    max_volts: float = 4.0
    max_current_ma: float = 27.5


@dataclass(frozen=True)
class Frame:
    """One stereo capture.

    ``left``/``right``: (H, W, 3) uint8 RGB images; ``volts``: (P,) the voltages actually applied
    (after quantisation); ``t_left_s``/``t_right_s``: capture timestamps (s, monotonic clock);
    ``truth_mm``: (K, 3) true node positions in the sample frame (twin only, else None) and
    ``truth_dz_mm``: (K,) true out-of-plane node displacements (twin only).
    """

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    volts: NDArray[np.float64]
    t_left_s: float
    t_right_s: float
    truth_mm: NDArray[np.float64] | None = None
    truth_dz_mm: NDArray[np.float64] | None = None


@runtime_checkable
class Backend(Protocol):
    """What every device offers to ``control``."""

    @property
    def n_ports(self) -> int: ...

    @property
    def limits(self) -> Limits: ...

    def apply(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Check ``volts`` (P,) against the limits, apply them, wait until settled; return the
        voltages actually applied (quantised). Raises :class:`LimitError` and applies nothing if
        any limit would be violated."""
        ...

    def capture(self) -> Frame:
        """Capture a stereo frame of the current (settled) state."""
        ...

    def reset(self) -> None:
        """Return to the flat, unactuated state (safe volts applied)."""
        ...

    def close(self) -> None:
        """Drive the safe state and release every handle. Idempotent."""
        ...

    def __enter__(self) -> Backend: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


def check_limits(
    volts: NDArray[np.float64],
    limits: Limits,
    current_matrix_ma_per_v: NDArray[np.float64],
    n_ports: int,
) -> NDArray[np.float64]:
    """Validate a voltage command; return it as a float array or raise :class:`LimitError`.

    ``current_matrix_ma_per_v`` (B, P) maps port volts to beam currents (mA), from the network.
    """
    v = np.asarray(volts, dtype=float).reshape(-1)
    if v.shape != (n_ports,):
        raise LimitError(f"volts: expected {n_ports} port voltages, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise LimitError("volts: every port voltage must be finite (got NaN or inf)")
    lo, hi = limits.min_volts, limits.max_volts
    bad = np.flatnonzero((v < lo - 1e-12) | (v > hi + 1e-12))
    if bad.size:
        raise LimitError(
            f"volts: port {bad[0]} = {v[bad[0]]:.4g} V is outside the allowed range [{lo}, {hi}] V"
        )
    i_ma = current_matrix_ma_per_v @ v
    worst = int(np.argmax(np.abs(i_ma))) if i_ma.size else 0
    if i_ma.size and abs(i_ma[worst]) > limits.max_current_ma * (1 + 1e-9):
        raise LimitError(
            f"volts: beam {worst} would carry {abs(i_ma[worst]):.2f} mA, above the "
            f"{limits.max_current_ma} mA limit"
        )
    return v


@runtime_checkable
class Clocked(Protocol):
    """A backend that also runs on a clock (the twin, and HIL in front of it): ``apply_timed``
    switches the volts now (checked as ``apply``) and the device moves towards its new state as
    ``advance(dt_ms)`` lets device time pass; ``static_dz_mm`` is the (K,) node displacement (mm)
    of the static state under the last volts. A sequence plays on it."""

    def apply_timed(self, volts: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def advance(self, dt_ms: float) -> None: ...

    def static_dz_mm(self) -> NDArray[np.float64]: ...


@runtime_checkable
class Streamed(Protocol):
    """A backend that plays a schedule on the wall clock (the rig: no device clock to drive).
    ``stream_open(period_ms)`` starts a stream of one frame every ``period_ms`` (refused before
    anything moves where the period is not well under the link's watchdog);
    ``stream_switch(volts)`` applies the volts now as the stream's next frame (checked as
    ``apply``, no settle pause) and returns those applied; ``stream_capture()`` captures a
    stereo frame now, with its timestamps (monotonic s); ``stream_close()`` ends the stream in the
    safe state. The link holds each frame at most a few periods: a stalled stream goes safe."""

    def stream_open(self, period_ms: float) -> None: ...

    def stream_switch(self, volts: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def stream_capture(self) -> Frame: ...

    def stream_close(self) -> None: ...
