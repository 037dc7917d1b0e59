"""Hardware-in-the-loop: the rig's own code path drives a simulated plant (the twin).

``control`` -> :class:`HilBackend.apply` -> :class:`~metatwin.rig.client.RigClient` -> TCP on loopback ->
``python -m metatwin.rig.server --emulate --key -`` (a separate process with a fresh random key: the
client proves it in its hello and checks the server's proof, as on the bench) ->
:class:`~metatwin.rig.actuator.Actuator` ->
:class:`~metatwin.rig.pca9685.PCA9685` driver -> smbus2 -> emulated PCA9685 registers. The server's
acknowledgement carries the emulated chips' output-pin duties; through the amplifier calibration
(the same file the server uses) they become the port voltages applied to the plant, and the
plant's frames come back as the camera frames. Only the physical parts are replaced: every check,
quantisation, framing and register write is the rig's.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Backend, Clocked, Frame, Limits
from metatwin.core.errors import ConfigError, DeviceError
from metatwin.rig.amplifier import Amplifier, load_config
from metatwin.rig.backend import ACCESS_KEYS, CAMERA_KEYS, LINK_KEYS, client_options, refuse_unknown
from metatwin.rig.client import Ack, ClientOptions, RigClient
from metatwin.rig.spawn import ServerProcess, start_server

DEFAULT_HIL_WATCHDOG_MS = 10_000.0  # the twin may take seconds to settle and render


class HilBackend:
    """A Backend whose commands travel the rig path before reaching ``plant``.

    ``client``: a controller connection to an emulating server; ``amplifier``: the server's
    calibration mapping; ``server``: the server process to stop on close (if this object owns it);
    ``close_plant``: whether :meth:`close` also closes the plant."""

    def __init__(
        self,
        plant: Backend,
        client: RigClient,
        amplifier: Amplifier,
        *,
        server: ServerProcess | None = None,
        close_plant: bool = True,
    ) -> None:
        if plant.n_ports != client.n_ports:
            raise ConfigError(f"hil: plant has {plant.n_ports} ports, the rig link {client.n_ports}")
        if not client.welcome.get("emulated"):
            raise ConfigError("hil: the rig server must run with --emulate (its outputs feed the plant)")
        self.plant = plant
        self.client = client
        self.amplifier = amplifier
        self.server = server
        self.close_plant = close_plant
        self.resends = 0
        self._closed = False
        self._timed = False  # whether the plant runs on its clock (apply_timed) since the last reset
        self._volts = self._drive(client.safe())

    @property
    def n_ports(self) -> int:
        return self.plant.n_ports

    @property
    def limits(self) -> Limits:
        return self.client.limits

    def plant_volts(self, ack: Ack) -> NDArray[np.float64]:
        """(P,) port volts (V) that the emulated outputs of ``ack`` give through the amplifier."""
        if ack.outputs is None:
            raise DeviceError("hil: the server reported no emulated outputs")
        return self.amplifier.to_volts(list(ack.outputs))

    def _drive(self, ack: Ack) -> NDArray[np.float64]:
        volts = self.plant_volts(ack)
        if self._timed:
            return np.asarray(self.plant.apply_timed(volts), dtype=float)  # type: ignore[attr-defined]
        return np.asarray(self.plant.apply(volts), dtype=float)

    def apply(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        self._volts = self._drive(self.client.set_volts(volts))
        return self._volts.copy()

    # ----- on a clock, where the plant runs on one (the twin: core.backend.Clocked) ----------------
    def apply_timed(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Send ``volts`` down the rig path now as a frame of a streamed schedule (the ``stream``
        message of the rig, :meth:`~metatwin.rig.client.RigClient.stream`); the volts the emulated
        outputs give switch the plant on its clock (:class:`~metatwin.core.backend.Clocked`). The
        plant's clock is not the wall clock (the twin runs slower than the device), so the frames
        carry no ``stall_ms``: the server's watchdog (``hil.watchdog_ms``) stays the only timer."""
        if not isinstance(self.plant, Clocked):
            raise ConfigError("hil: the plant does not run on a clock (apply_timed, advance)")
        self._timed = True
        self._volts = self._drive(self.client.stream(volts))
        return self._volts.copy()

    def advance(self, dt_ms: float) -> None:
        if isinstance(self.plant, Clocked):
            self.plant.advance(dt_ms)

    def static_dz_mm(self) -> NDArray[np.float64]:
        if not isinstance(self.plant, Clocked):
            raise ConfigError("hil: the plant does not run on a clock (apply_timed, advance)")
        return self.plant.static_dz_mm()

    def capture(self) -> Frame:
        if not self.client.holding():
            self._volts = self._drive(self.client.resend())
            self.resends += 1
        return self.plant.capture()

    def reset(self) -> None:
        self._timed = False
        ack = self.client.safe()
        self.plant.reset()
        volts = self.plant_volts(ack)  # the calibration's safe volts (0 V with the shipped table)
        self._volts = np.asarray(self.plant.apply(volts), dtype=float) if np.any(volts != 0) else volts

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self._drive(self.client.safe())
            finally:
                self.client.close()
                if self.server is not None:
                    self.server.stop()
        finally:
            if self.close_plant:
                self.plant.close()

    def __enter__(self) -> HilBackend:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_hil(
    plant: Backend,
    sample_name: str,
    *,
    watchdog_ms: float = DEFAULT_HIL_WATCHDOG_MS,
    calibration: str | None = None,
    limits: Limits | None = None,
    current_matrix_ma_per_v: NDArray[np.float64] | None = None,
    options: ClientOptions | None = None,
    close_plant: bool = True,
    ready_timeout_s: float = 30.0,
    **scenario: Any,
) -> HilBackend:
    """Start an emulating rig server on 127.0.0.1 (ephemeral port, separate process) and return a
    Backend that drives ``plant`` through it.

    ``sample_name``: the preset the server checks currents against (and, unless
    ``current_matrix_ma_per_v`` (B, P) is given, the client too); ``limits``: default
    ``plant.limits``; ``calibration``: the rig calibration TOML (default shipped file) used by both
    the server and the output->volts mapping; ``watchdog_ms``: the server's watchdog (default
    10 s: the twin is slow); ``close_plant``: :meth:`HilBackend.close` also closes ``plant``;
    ``scenario``: the other ``[hil]`` keys of a scenario: the link's ``timeout_s``,
    ``connect_timeout_s``, ``retries``, ``backoff_s``, ``backoff_max_s``, and the rig-only
    ``cameras``, ``settle_s``, ``camera_*``, ``rig_key`` and ``rig_ca`` keys (ignored: in HIL the
    twin renders the frames and settles itself, and the server gets a fresh key of its own), so
    that one scenario file serves ``--backend hil`` and ``--backend rig``.
    """
    from metatwin.core.network import build_network
    from metatwin.core.samples import get_sample

    refuse_unknown(scenario, (*LINK_KEYS, *CAMERA_KEYS, *ACCESS_KEYS, "cameras", "settle_s"))
    if not (isinstance(watchdog_ms, int | float) and not isinstance(watchdog_ms, bool) and watchdog_ms > 0):
        raise ConfigError(f"hil.watchdog_ms = {watchdog_ms!r}; expected a positive number of ms")
    if options is None:
        options = client_options(**{k: scenario[k] for k in LINK_KEYS if k in scenario})

    sample = get_sample(sample_name)
    if plant.n_ports != sample.n_ports:
        raise ConfigError(f"hil: plant has {plant.n_ports} ports, sample {sample_name} has {sample.n_ports}")
    lim = limits or plant.limits
    matrix = current_matrix_ma_per_v
    if matrix is None:
        matrix = build_network(sample).current_matrix
    amplifier = load_config(calibration).mapping(sample.n_ports)
    server = start_server(sample_name, watchdog_ms=watchdog_ms, calibration=calibration, limits=lim,
                          ready_timeout_s=ready_timeout_s)
    try:
        client = RigClient(server.host, server.port, matrix, lim, options=options, key=server.key)
    except Exception:
        server.stop()
        raise
    try:
        return HilBackend(plant, client, amplifier, server=server, close_plant=close_plant)
    except Exception:
        client.close()
        server.stop()
        raise
