"""The control computer's side of the rig link (blocking sockets, one request at a time).

:class:`RigClient` connects (in TLS when given a context), answers the server's challenge with
its hello (with the rig key: a proof that it holds the key, and it checks the server's proof in
the welcome; :mod:`metatwin.rig.auth`), and sends commands with increasing sequence numbers.
Every request has a timeout; a broken or silent link is closed and reopened with exponential
backoff, and the same request (same ``seq``) is sent again: the server acknowledges a repeated
``seq`` without applying anything twice. A schedule streams as ``stream`` frames (:meth:`RigClient.stream`),
each held by the server at most its ``stall_ms``. Before sending, a voltage command is checked again here:
the drive limits and the beam-current limit (``current_matrix``, from the sample's resistor
network) and the calibrated range the server announced.
"""

from __future__ import annotations

import contextlib
import itertools
import socket
import ssl
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Limits, check_limits
from metatwin.core.errors import ConfigError, DeviceError, LimitError
from metatwin.rig import auth, protocol

Connect = Callable[[tuple[str, int], float], socket.socket]


@dataclass(frozen=True)
class ClientOptions:
    """Timeouts (s) and the reconnect policy: ``retries`` reconnections per request, waiting
    ``backoff_s`` then doubling up to ``backoff_max_s``."""

    connect_timeout_s: float = 2.0
    timeout_s: float = 2.0
    retries: int = 5
    backoff_s: float = 0.05
    backoff_max_s: float = 1.0


@dataclass(frozen=True)
class Ack:
    """What the server applied: ``volts`` (P,) quantised port volts (V), ``counts`` every
    channel's count, ``outputs`` the emulated output-pin duties (``None`` on hardware);
    ``t_s``: the server's monotonic time of the write (s; stream frames only, else None)."""

    seq: int
    volts: NDArray[np.float64]
    counts: tuple[int, ...]
    outputs: tuple[int, ...] | None
    repeat: bool
    t_s: float | None = None


def link_access(rig_key: str | None, rig_ca: str | None) -> tuple[bytes | None, ssl.SSLContext | None]:
    """The rig key in file ``rig_key`` and a TLS context trusting ``rig_ca`` (each None when not given)."""
    for name, value in (("rig_key", rig_key), ("rig_ca", rig_ca)):
        if value is not None and (not isinstance(value, str) or not value):
            raise ConfigError(f"hil.{name} = {value!r}; expected the path of a file")
    from metatwin.rig.tls import client_context

    key = auth.load_key(rig_key) if rig_key else None
    tls = client_context(rig_ca) if rig_ca else None
    return key, tls


def _connect(address: tuple[str, int], timeout_s: float) -> socket.socket:
    return socket.create_connection(address, timeout=timeout_s)


class _Incompatible(DeviceError):
    """The server answered but cannot serve this controller (version, port count, key, TLS): not retried."""


class RigClient:
    """A controller (or ``role="monitor"``) connection to a rig server at ``host:port``.

    ``current_matrix_ma_per_v`` (B, P) and ``limits`` are the control side's own copy of the
    limits; ``key``: the rig key (None: only a server without a key is accepted); ``tls``: a
    client TLS context (:func:`metatwin.rig.tls.client_context`; None: plain TCP); ``connect``
    and ``sleep`` are passed in for tests. Connects on construction."""

    def __init__(
        self,
        host: str,
        port: int,
        current_matrix_ma_per_v: NDArray[np.float64],
        limits: Limits,
        *,
        role: str = "controller",
        options: ClientOptions = ClientOptions(),
        connect: Connect = _connect,
        sleep: Callable[[float], None] = time.sleep,
        session: str | None = None,
        key: bytes | None = None,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.address = (host, port)
        self._key = key
        self._tls = tls
        self.current_matrix = np.asarray(current_matrix_ma_per_v, dtype=float)
        self.n_ports = int(self.current_matrix.shape[1])
        self.limits = limits
        self.role = role
        self.options = options
        self._connect = connect
        self._sleep = sleep
        self.session = session or uuid.uuid4().hex
        self._seq = itertools.count(1)
        self._sock: socket.socket | None = None
        self.welcome: dict[str, Any] = {}
        self.reconnects = 0  # successful reconnections after the first connection
        self.welcome_count = 0
        self.last_ack: Ack | None = None
        self._last_command: dict[str, Any] | None = None
        self._request(None)  # connect (with the same retries and backoff as every request)

    # ----- connection -----------------------------------------------------------------------
    def _where(self) -> str:
        return f"{self.address[0]}:{self.address[1]}"

    def _open(self) -> None:
        try:
            sock = self._connect(self.address, self.options.connect_timeout_s)
        except OSError as exc:
            raise DeviceError(f"rig link: cannot connect to {self._where()} ({exc})") from None
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._tls is not None:
                sock.settimeout(self.options.connect_timeout_s)
                try:
                    sock = self._tls.wrap_socket(sock, server_hostname=self.address[0])
                except ssl.SSLCertVerificationError as exc:  # retrying cannot help
                    raise _Incompatible(f"rig link: TLS with {self._where()}: the server's certificate does not "
                                        f"check against --rig-ca ({exc.verify_message})") from None
                except ssl.SSLError as exc:
                    raise _Incompatible(f"rig link: TLS with {self._where()} failed ({exc.reason or exc}; "
                                        "is the server started with --tls?)") from None
            sock.settimeout(self.options.timeout_s)
            reply = self._hello(sock)
        except (OSError, DeviceError):
            sock.close()
            raise
        if reply.get("n_ports") != self.n_ports:
            sock.close()
            raise _Incompatible(
                f"rig link: server drives {reply.get('n_ports')} ports ({reply.get('sample')}), "
                f"this controller expects {self.n_ports}"
            )
        self._sock = sock
        self.welcome = reply

    def _hello(self, sock: socket.socket) -> dict[str, Any]:
        """Answer the server's challenge; return its welcome once the server has proven the key."""
        where = self._where()
        try:
            challenge = protocol.recv_message(sock)
        except TimeoutError:
            hint = "" if self._tls is not None else "; a server started with --tls needs --rig-ca FILE"
            raise TimeoutError(f"no challenge within {self.options.timeout_s:g} s{hint}") from None
        if challenge.get("type") == "refused":
            raise DeviceError(f"rig link: server refused the connection: {str(challenge.get('reason'))[:200]}")
        if challenge.get("type") != "challenge" or challenge.get("version") != protocol.VERSION:
            raise _Incompatible(f"rig link: {where} did not open with a protocol-{protocol.VERSION} challenge "
                                f"(got {str(challenge)[:80]}); is it a metatwin rig server of this version?")
        server_nonce = auth.from_hex(challenge.get("nonce"), auth.NONCE_BYTES)
        method = challenge.get("auth")
        if server_nonce is None or method not in ("none", "hmac-sha256"):
            raise _Incompatible(f"rig link: {where} sent a malformed challenge ({str(challenge)[:80]})")
        hello: dict[str, Any] = {"type": "hello", "version": protocol.VERSION, "role": self.role,
                                 "session": self.session}
        client_nonce = auth.new_nonce()
        if method == "hmac-sha256":
            if self._key is None:
                raise _Incompatible(f"rig link: {where} requires the rig key: pass --rig-key FILE (or hil.rig_key)")
            hello["nonce"] = client_nonce.hex()
            hello["proof"] = auth.proof(self._key, "client", protocol.VERSION, server_nonce, client_nonce,
                                        self.role, self.session)
        elif self._key is not None:
            raise _Incompatible(f"rig link: {where} has no key (started without --key), so it cannot prove "
                                "it is the rig; connect without --rig-key to accept that")
        protocol.send_message(sock, hello)
        reply = protocol.recv_message(sock)
        if reply.get("type") != "welcome":
            reason = str(reply.get("reason", reply))[:200]
            if reply.get("code") == "auth":
                raise _Incompatible(f"rig link: {where} refused the connection: {reason} (--rig-key must be "
                                    "the server's --key file)")
            if reply.get("code") == "protocol":  # version or hello format: retrying cannot help
                raise _Incompatible(f"rig link: server refused hello: {reason}")
            raise DeviceError(f"rig link: server refused hello: {reason}")
        if self._key is not None:
            expected = auth.proof(self._key, "server", protocol.VERSION, server_nonce, client_nonce,
                                  self.role, self.session)
            if not auth.proofs_match(expected, reply.get("proof")):
                raise _Incompatible(f"rig link: {where} did not prove it holds the rig key (another key, or "
                                    "not this rig's server); nothing was sent")
        return reply

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _request(self, message: dict[str, Any] | None) -> dict[str, Any]:
        """Send ``message`` and return the reply, reconnecting and resending on link failures
        (``None``: only make sure the link is open; returns the welcome).

        Each attempt that fails (refused connection, timeout, closed link, bad frame) closes the
        socket, waits ``backoff_s`` (doubling up to ``backoff_max_s``), reconnects and sends the
        same message again - for ``set``/``safe`` with the same ``seq``."""
        delay = self.options.backoff_s
        last: Exception | None = None
        for attempt in range(self.options.retries + 1):
            if attempt:
                self._sleep(delay)
                delay = min(2 * delay, self.options.backoff_max_s)
            try:
                if self._sock is None:
                    self._open()
                    self.reconnects += self.welcome_count > 0
                    self.welcome_count += 1
                assert self._sock is not None
                if message is None:
                    return self.welcome
                protocol.send_message(self._sock, message)
                reply = protocol.recv_message(self._sock)
            except _Incompatible:
                self._drop()
                raise
            except (OSError, DeviceError) as exc:
                last = exc
                self._drop()
                continue
            if reply.get("type") == "refused":
                code, reason = reply.get("code"), reply.get("reason", "")
                if code == "limit":
                    raise LimitError(f"rig refused the command: {reason}")
                raise DeviceError(f"rig refused {message.get('type')}: {reason} ({code})")
            return reply
        what = "no answer" if message is not None else "cannot connect"
        raise DeviceError(
            f"rig link: {what} from {self.address[0]}:{self.address[1]} after "
            f"{self.options.retries + 1} attempts ({last})"
        )

    # ----- commands -------------------------------------------------------------------------
    def check(self, volts: NDArray[np.float64] | list[float]) -> NDArray[np.float64]:
        """Validate ``volts`` (P,) (V) against the limits, the current limit and the server's
        calibrated range; return them as floats or raise :class:`LimitError`."""
        v = check_limits(np.asarray(volts, dtype=float), self.limits, self.current_matrix, self.n_ports)
        lo = np.asarray(self.welcome.get("volts_min", [-np.inf] * self.n_ports), dtype=float)
        hi = np.asarray(self.welcome.get("volts_max", [np.inf] * self.n_ports), dtype=float)
        bad = np.flatnonzero((v < lo - 1e-9) | (v > hi + 1e-9))
        if bad.size:
            p = int(bad[0])
            raise LimitError(
                f"volts: port {p} = {v[p]:.4g} V is outside the rig's calibrated range [{lo[p]:.4g}, "
                f"{hi[p]:.4g}] V"
            )
        return v

    def _ack(self, reply: dict[str, Any], seq: int) -> Ack:
        if reply.get("type") != "ack" or reply.get("seq") != seq:
            raise DeviceError(f"rig link: expected ack of seq {seq}, got {str(reply)[:120]}")
        outputs = reply.get("outputs")
        try:
            volts = np.asarray(reply["volts"], dtype=float).reshape(-1)
            counts = tuple(int(c) for c in reply["counts"])
        except (KeyError, TypeError, ValueError):
            raise DeviceError(f"rig link: malformed ack {str(reply)[:120]}") from None
        try:  # what the server says it applied must itself be within the limits
            check_limits(volts, self.limits, self.current_matrix, self.n_ports)
        except LimitError as exc:
            if self.role == "controller" and reply.get("type") == "ack" and counts:
                with contextlib.suppress(DeviceError, LimitError):
                    self._request({"type": "safe", "seq": next(self._seq)})
            raise DeviceError(f"rig link: the server reports an applied state outside the limits ({exc}); "
                              "safe state requested") from None
        t_s = reply.get("t_s")
        ack = Ack(seq, volts, counts, None if outputs is None else tuple(outputs), bool(reply.get("repeat")),
                  float(t_s) if isinstance(t_s, int | float) and not isinstance(t_s, bool) else None)
        self.last_ack = ack
        return ack

    def set_volts(self, volts: NDArray[np.float64] | list[float]) -> Ack:
        """Apply ``volts`` (P,) (V) on the rig; return what was applied."""
        v = self.check(volts)
        seq = next(self._seq)
        self._last_command = {"type": "set", "seq": seq, "volts": v.tolist()}
        return self._ack(self._request(self._last_command), seq)

    def stream(self, volts: NDArray[np.float64] | list[float], stall_ms: float | None = None) -> Ack:
        """Apply ``volts`` (P,) (V) now as one frame of a streamed schedule (checked as
        :meth:`set_volts`): the server writes the safe state when neither the next frame nor a
        ``set``/``safe`` comes within ``stall_ms`` (ms, at most its watchdog; None: only the
        watchdog). The ack's ``t_s`` is the server's time of the write."""
        if not self.welcome.get("stream"):
            raise DeviceError(f"rig link: the server at {self._where()} does not take streamed schedules "
                              "(an older metatwin rig server)")
        v = self.check(volts)
        seq = next(self._seq)
        self._last_command = {"type": "stream", "seq": seq, "volts": v.tolist()}
        if stall_ms is not None:
            self._last_command["stall_ms"] = float(stall_ms)
        return self._ack(self._request(self._last_command), seq)

    def safe(self) -> Ack:
        """Drive every port to the safe state."""
        seq = next(self._seq)
        self._last_command = {"type": "safe", "seq": seq}
        return self._ack(self._request(self._last_command), seq)

    def ping(self) -> dict[str, Any]:
        """``{seq, safe}``: the last command the server holds and whether it is in the safe state
        (feeds the watchdog)."""
        return self._request({"type": "ping"})

    def status(self) -> dict[str, Any]:
        """Read-back of the chips' registers (and emulated outputs); see :mod:`metatwin.rig.protocol`."""
        return self._request({"type": "status"})

    def holding(self) -> bool:
        """Whether the server still holds this client's last command (not dropped to the safe
        state by the watchdog or a reconnect since). Feeds the watchdog."""
        pong = self.ping()
        if self.last_ack is None:
            return True
        return bool(pong.get("holding")) and pong.get("seq") == self.last_ack.seq

    def resend(self) -> Ack:
        """Send the last command again with its own ``seq`` (the server re-writes it if it went
        safe meanwhile, and applies nothing else)."""
        if self._last_command is None:
            raise DeviceError("rig link: no command to resend")
        seq = int(self._last_command["seq"])
        return self._ack(self._request(self._last_command), seq)

    def close(self) -> None:
        """Close the link (the server then drives the safe state). Idempotent."""
        self._drop()

    def __enter__(self) -> RigClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
