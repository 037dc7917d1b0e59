"""The real rig as a :class:`metatwin.core.backend.Backend`: the link to the Pi plus the two cameras.

``apply`` checks the command (limits, beam currents, calibrated range), sends it, waits the settle
pause (paper: 0.1 s) and returns the quantised volts the server applied. ``capture`` first asks
the server whether it still holds that command; if the watchdog or a reconnect dropped it to the
safe state, the same command is resent by its sequence number and the settle pause repeated, so a
frame always shows the commanded state. ``close`` drives the safe state and releases everything.

A schedule plays on the wall clock (:class:`metatwin.core.backend.Streamed`): ``stream_open``
checks that the frame period is well under the server's watchdog (at most a quarter of it),
``stream_switch`` sends each frame as a ``stream`` message held by the server at most
:data:`STALL_PERIODS` periods (a stalled stream goes safe; the watchdog stays armed),
``stream_capture`` grabs the cameras at once (timestamped, no settle pause), and
``stream_close`` ends the stream in the safe state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Frame, Limits
from metatwin.core.errors import ConfigError
from metatwin.rig.cameras import CameraSpec, StereoSource, open_stereo, parse_sources
from metatwin.rig.client import ClientOptions, RigClient, link_access
from metatwin.rig.protocol import parse_host_port

DEFAULT_SETTLE_S = 0.1
#: a streamed frame holds at most this many frame periods before the server drives the safe state
STALL_PERIODS = 5.0
#: the frame period of a stream may be at most this fraction of the server's watchdog
PERIOD_OF_WATCHDOG = 0.25


class RigBackend:
    """``client``: a controller :class:`RigClient`; ``cameras``: any stereo source."""

    def __init__(
        self,
        client: RigClient,
        cameras: StereoSource,
        *,
        settle_s: float = DEFAULT_SETTLE_S,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not settle_s >= 0:
            raise ConfigError(f"rig settle_s must be >= 0 s, got {settle_s!r}")
        self.client = client
        self.cameras = cameras
        self.settle_s = settle_s
        self._sleep = sleep
        self._volts = np.asarray(client.safe().volts, dtype=float)
        self.resends = 0
        self._closed = False
        self._stall_ms: float | None = None  # while a stream is open: each frame's stall_ms
        self.stream_acks: list[tuple[float, float | None]] = []  # (client send time, server write time) s

    @property
    def n_ports(self) -> int:
        return self.client.n_ports

    @property
    def limits(self) -> Limits:
        return self.client.limits

    def apply(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        ack = self.client.set_volts(volts)
        self._sleep(self.settle_s)
        self._volts = ack.volts
        return ack.volts.copy()

    def capture(self) -> Frame:
        if not self.client.holding():
            self._volts = self.client.resend().volts
            self.resends += 1
            self._sleep(self.settle_s)
        shot = self.cameras.capture()
        return Frame(shot.left, shot.right, self._volts.copy(), shot.t_left_s, shot.t_right_s)

    def reset(self) -> None:
        self._volts = self.client.safe().volts
        self._sleep(self.settle_s)

    # ----- a schedule on the wall clock (core.backend.Streamed) -----------------------------------
    def stream_open(self, period_ms: float) -> None:
        """Start streaming one frame every ``period_ms`` (ms); ConfigError, with nothing sent, when
        the period is not at most PERIOD_OF_WATCHDOG of the server's watchdog."""
        watchdog_ms = float(self.client.welcome.get("watchdog_ms", 0.0))
        if not (period_ms > 0 and period_ms <= PERIOD_OF_WATCHDOG * watchdog_ms):
            raise ConfigError(f"a schedule of one frame every {period_ms:.1f} ms needs a rig watchdog of at least "
                              f"{period_ms / PERIOD_OF_WATCHDOG:.0f} ms; the server's is {watchdog_ms:.0f} ms "
                              "(metatwin rig serve --watchdog-ms N, or a higher sequence.fps)")
        self._stall_ms = min(STALL_PERIODS * period_ms, watchdog_ms)
        self.stream_acks = []

    def stream_switch(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Send ``volts`` (P,) as the stream's next frame now; return the volts applied."""
        if self._stall_ms is None:
            raise ConfigError("stream_switch before stream_open")
        t = time.monotonic()
        ack = self.client.stream(volts, self._stall_ms)
        self.stream_acks.append((t, ack.t_s))
        self._volts = ack.volts
        return ack.volts.copy()

    def stream_capture(self) -> Frame:
        """A stereo frame now, timestamped by the cameras (no settle pause, no resend)."""
        shot = self.cameras.capture()
        return Frame(shot.left, shot.right, self._volts.copy(), shot.t_left_s, shot.t_right_s)

    def stream_close(self) -> None:
        """End the stream: the safe state."""
        self._stall_ms = None
        self._volts = self.client.safe().volts

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.client.safe()
        finally:
            self.client.close()  # the server drives the safe state on disconnect too
            self.cameras.close()

    def __enter__(self) -> RigBackend:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_cameras(cameras: StereoSource | tuple[CameraSpec, CameraSpec] | str, **camera: Any) -> StereoSource:
    """A stereo source from a source object, a (left, right) pair of :class:`CameraSpec`, or text
    for :func:`metatwin.rig.cameras.parse_sources` (a replay folder, or ``LEFT,RIGHT``: device indices,
    video files, URLs); ``camera``: width, height, fps, exposure for text sources."""
    if isinstance(cameras, str):
        return parse_sources(cameras, **camera)
    if isinstance(cameras, tuple):
        if len(cameras) != 2 or not all(isinstance(c, CameraSpec) for c in cameras):
            raise ConfigError("rig cameras: expected a (left, right) pair of CameraSpec")
        return open_stereo(cameras[0], cameras[1])
    return cameras


def client_options(timeout_s: float | None = None, connect_timeout_s: float | None = None,
                   retries: int | None = None, backoff_s: float | None = None,
                   backoff_max_s: float | None = None) -> ClientOptions:
    """:class:`ClientOptions` from scenario keys (``None``: the default), checked."""
    given = {"timeout_s": timeout_s, "connect_timeout_s": connect_timeout_s, "backoff_s": backoff_s,
             "backoff_max_s": backoff_max_s}
    for key, value in given.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float) or not value > 0):
            raise ConfigError(f"hil.{key} = {value!r}; expected a positive number of seconds")
    if retries is not None and (isinstance(retries, bool) or not isinstance(retries, int) or retries < 0):
        raise ConfigError(f"hil.retries = {retries!r}; expected an int >= 0")
    kw: dict[str, Any] = {k: float(v) for k, v in given.items() if v is not None}
    if retries is not None:
        kw["retries"] = retries
    return ClientOptions(**kw)


def refuse_unknown(options: dict[str, Any], allowed: tuple[str, ...]) -> None:
    """ConfigError naming the first unknown scenario option of ``[hil]``."""
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ConfigError(f"hil.{unknown[0]} is not an option; allowed: {', '.join(allowed)}")


CAMERA_KEYS = ("camera_width", "camera_height", "camera_fps", "camera_exposure")
LINK_KEYS = ("timeout_s", "connect_timeout_s", "retries", "backoff_s", "backoff_max_s")
ACCESS_KEYS = ("rig_key", "rig_ca")


def open_rig(
    host_port: str,
    sample_name: str,
    cameras: StereoSource | tuple[CameraSpec, CameraSpec] | str,
    *,
    limits: Limits | None = None,
    current_matrix_ma_per_v: NDArray[np.float64] | None = None,
    settle_s: float = DEFAULT_SETTLE_S,
    options: ClientOptions | None = None,
    rig_key: str | None = None,
    rig_ca: str | None = None,
    **scenario: Any,
) -> RigBackend:
    """Connect to a rig server and return it as a Backend.

    ``host_port``: ``"HOST:PORT"`` of ``metatwin rig serve``; ``sample_name``: a preset of
    :func:`metatwin.core.samples.get_sample` (its resistor network gives the current matrix unless
    ``current_matrix_ma_per_v`` (B, P) is passed, e.g. for a cut beam); ``cameras``: a stereo
    source, a ``(left, right)`` pair of :class:`~metatwin.rig.cameras.CameraSpec`, or text (a replay
    folder, or ``LEFT,RIGHT`` device indices / video files / URLs); ``limits``: default
    :class:`metatwin.core.backend.Limits` (0-4 V, 27.5 mA); ``settle_s``: pause after each command (s);
    ``rig_key``: the rig key file (``metatwin rig keygen``) the server's ``--key`` holds;
    ``rig_ca``: the certificate (authority) file to check a ``--tls`` server with.
    ``scenario``: the ``[hil]`` keys of a scenario: ``camera_width``/``camera_height`` (px),
    ``camera_fps``, ``camera_exposure`` (driver units), ``timeout_s``, ``connect_timeout_s``,
    ``retries``, ``backoff_s``, ``backoff_max_s`` (the link), and the HIL-only ``watchdog_ms``,
    ``calibration`` (ignored here: they belong to the server). The server must drive as many
    ports as the sample has.
    """
    refuse_unknown(scenario, (*CAMERA_KEYS, *LINK_KEYS, "watchdog_ms", "calibration"))
    host, port = parse_host_port(host_port)
    key, tls = link_access(rig_key, rig_ca)
    if current_matrix_ma_per_v is None:
        from metatwin.core.network import build_network
        from metatwin.core.samples import get_sample

        current_matrix_ma_per_v = build_network(get_sample(sample_name)).current_matrix
    if options is None:
        options = client_options(**{k: scenario[k] for k in LINK_KEYS if k in scenario})
    camera = {k[len("camera_"):]: scenario[k] for k in CAMERA_KEYS if k in scenario}
    source = open_cameras(cameras, **camera)
    try:
        client = RigClient(host, port, current_matrix_ma_per_v, limits or Limits(), options=options, key=key,
                           tls=tls)
    except Exception:
        source.close()
        raise
    try:
        return RigBackend(client, source, settle_s=settle_s)
    except Exception:
        client.close()
        source.close()
        raise
