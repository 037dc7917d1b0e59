"""The clock a sequence plays on: the device's own (the twin, HIL) or the wall clock (the rig).

Both give the playback (:func:`metatwin.control.sequences.play.play`) the same steps, at instants
in s from the start of the schedule: ``start()``, ``switch_at(t, volts)`` (the volts switch then),
``capture_at(t)`` (a stereo frame taken then: returned with the instant it was taken on the
device's clock, collected in ``captures`` on the wall clock), ``static_dz_mm()`` (where the device
knows its static state: the twin) and ``stop()``.

- :class:`DeviceClock` drives a :class:`~metatwin.core.backend.Clocked` backend: time passes only
  as ``advance`` lets it, so the instants are exact and a capture takes no device time. The
  measurement may run between frames (``realtime = False``).
- :class:`WallClock` drives a :class:`~metatwin.core.backend.Streamed` backend on the monotonic
  clock: it sleeps until each switch's instant and streams the frame, while a camera thread
  captures each frame ``lead`` before the next switch, ``lead`` being the median time the
  cameras took so far, so that the shot is taken just before it; the shot's instant is the mean
  of the two cameras' timestamps. The switches never wait for the cameras: a camera slower than
  the frame rate falls behind, its shots taken later and later (each scored at its own instant),
  while the schedule keeps its rate, and ends (the safe state) at its last shot's instant. Nothing
  else may run between frames (``realtime = True``): the shots are measured after the stream. A
  switch that is late is not made up for: the next one waits for its own instant.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Clocked, Frame, Streamed
from metatwin.core.errors import ConfigError

__all__ = ["START_DELAY_S", "DeviceClock", "WallClock", "clock_for"]

F64 = NDArray[np.float64]

#: the wall clock's schedule starts this long after ``start`` (s), so its first switch is on time
START_DELAY_S = 0.05


class DeviceClock:
    """The device's own clock (see the module doc); ``dynamics_s`` sums the wall time of the
    switches and the integration."""

    realtime = False

    def __init__(self, backend: Clocked) -> None:
        self.backend = backend
        self.t_s = 0.0
        self.dynamics_s = 0.0

    def start(self) -> None:
        self.backend.reset()  # type: ignore[attr-defined]
        self.t_s = 0.0

    def _run_to(self, t_s: float) -> None:
        if t_s > self.t_s:
            t0 = time.perf_counter()
            self.backend.advance((t_s - self.t_s) * 1e3)
            self.dynamics_s += time.perf_counter() - t0
            self.t_s = t_s

    def switch_at(self, t_s: float, volts: F64) -> tuple[F64, float]:
        self._run_to(t_s)
        t0 = time.perf_counter()
        applied = np.asarray(self.backend.apply_timed(volts), dtype=float)
        self.dynamics_s += time.perf_counter() - t0
        return applied, self.t_s

    def static_dz_mm(self) -> F64 | None:
        return np.asarray(self.backend.static_dz_mm(), dtype=float)

    def capture_at(self, t_s: float) -> tuple[Frame, float]:
        self._run_to(t_s)
        return self.backend.capture(), self.t_s  # type: ignore[attr-defined]

    def stop(self) -> None:
        return None


class WallClock:
    """The wall clock (see the module doc); ``clock``/``sleep`` are injected for tests.
    ``switch_s``: the instants the frames were actually sent (s from the start); ``captures``:
    the shots in order, each with its instant (s from the start), once :meth:`stop` returns;
    ``dynamics_s``: the wall time of the stream."""

    realtime = True

    def __init__(self, backend: Streamed, fps: float, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.backend = backend
        self.period_ms = 1e3 / fps
        self._clock, self._sleep = clock, sleep
        self.t0 = 0.0
        self.durations: list[float] = []
        self.switch_s: list[float] = []
        self.captures: list[tuple[Frame, float]] = []
        self.dynamics_s = 0.0
        self._requests: queue.Queue[float | None] = queue.Queue()
        self._camera: threading.Thread | None = None
        self._error: BaseException | None = None
        self._end_s = 0.0

    def start(self) -> None:
        self.backend.stream_open(self.period_ms)
        reset = getattr(self.backend, "reset", None)
        if reset is not None:
            reset()  # at rest under the safe volts (with the backend's settle pause)
        self.durations, self.switch_s, self.captures, self._error, self._end_s = [], [], [], None, 0.0
        self._camera = threading.Thread(target=self._shoot, name="sequence-camera", daemon=True)
        self.t0 = self._clock() + START_DELAY_S
        self._camera.start()

    def _wait(self, t_s: float) -> None:
        left = self.t0 + t_s - self._clock()
        if left > 0:
            self._sleep(left)

    def switch_at(self, t_s: float, volts: F64) -> tuple[F64, float]:
        if self._error is not None:
            raise self._error
        self._wait(t_s)
        t = self._clock() - self.t0
        applied = np.asarray(self.backend.stream_switch(volts), dtype=float)
        self.switch_s.append(t)
        return applied, t

    def static_dz_mm(self) -> F64 | None:
        return None

    @property
    def lead_s(self) -> float:
        return float(np.median(self.durations)) if self.durations else 0.0

    def capture_at(self, t_s: float) -> None:
        """Ask the camera thread for a shot at ``t_s``; it lands in :attr:`captures`."""
        self._end_s = max(self._end_s, t_s)
        self._requests.put(t_s)

    def _shoot(self) -> None:
        while (t_s := self._requests.get()) is not None:
            try:
                self._wait(t_s - self.lead_s)
                asked = self._clock()
                frame = self.backend.stream_capture()
                taken = 0.5 * (frame.t_left_s + frame.t_right_s)
                self.durations.append(max(0.0, taken - asked))
                self.captures.append((frame, taken - self.t0))
            except BaseException as exc:  # handed to the streaming thread, which stops the stream
                self._error = exc
                return

    def stop(self) -> None:
        """End the stream (the safe state) at the schedule's end, the last shot's instant, then
        wait for the camera thread's shots (a camera that fell behind takes its last ones after
        the end: they show the safe state, at their own instants)."""
        try:
            if self._error is None:
                self._wait(self._end_s)
            self.dynamics_s = self._clock() - self.t0
        finally:
            self.backend.stream_close()
            if self._camera is not None:
                self._requests.put(None)
                self._camera.join()
        if self._error is not None:
            raise self._error


def clock_for(backend: Any, fps: float) -> DeviceClock | WallClock:
    """The backend's clock: its own where it runs on one, else the wall clock where it streams."""
    if isinstance(backend, Clocked):
        return DeviceClock(backend)
    if isinstance(backend, Streamed):
        return WallClock(backend, fps)
    raise ConfigError("a sequence plays on a clocked backend (the twin, --backend hil) or a streaming one "
                      "(the rig, --backend rig)")
