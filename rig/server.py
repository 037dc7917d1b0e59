"""The Pi server: one TCP controller at a time drives the :class:`~metatwin.rig.actuator.Actuator`.

``metatwin rig serve --bind HOST:PORT [--key FILE] [--tls CERT KEY] [--watchdog-ms N] [--emulate]
[--sample S]`` (or ``python -m metatwin.rig.server ...``). Messages are those of
:mod:`metatwin.rig.protocol`. Access rules:

- with ``--key`` every connection, controller or monitor, must prove it holds the key in its
  hello (:mod:`metatwin.rig.auth`) before anything else is answered; every failure gets the same
  refusal, the connection is closed, and the refusal is logged with the peer and the time; the
  refusal to an address that keeps failing waits longer each time (never an accepted hello);
- without a key the server listens on loopback only, unless ``--insecure`` (announced at start);
- ``--tls CERT KEY`` wraps the link in TLS (:mod:`metatwin.rig.tls`).

Safety rules:

- the safe state is written at start-up (the actuator initialises the chips with it), when the
  controller disconnects, when the watchdog expires (no valid message from the controller within
  ``--watchdog-ms``; any message, ``ping`` included, feeds it), on any unexpected exception, and on
  SIGTERM/SIGINT or any other exit of :func:`serve`;
- a ``stream`` frame with ``stall_ms`` holds at most that long: when the next frame (or a
  ``set``/``safe``) has not come by then, the safe state is written (a stalled stream), while the
  watchdog stays armed as for every command;
- a command is checked completely (format, limits, calibration) before anything is written; a
  refusal leaves the outputs as they were;
- a second controller is refused while one is connected; monitors may only read ``status``.

Once listening, the server prints ``metatwin rig: listening on HOST:PORT ...`` on stdout (flushed):
a parent that started it with port 0 reads the port from that line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import json
import os
import signal
import socket
import ssl
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from metatwin.core.backend import Limits
from metatwin.core.errors import DeviceError, LimitError, MetatwinError
from metatwin.rig import auth, protocol
from metatwin.rig.actuator import Actuator
from metatwin.rig.protocol import ProtocolError

if TYPE_CHECKING:
    from metatwin.rig.emulator import EmulatedI2C

MAX_CONNECTIONS = 16  # authenticated connections
MAX_PENDING = 64  # connections that have not finished their hello
MAX_PENDING_PER_HOST = 8
MAX_SESSION_CHARS = 64
HELLO_TIMEOUT_S = 10.0
AUTH_NAME = "hmac-sha256"


@dataclass
class _Conn:
    peer: str
    host: str = ""
    role: str | None = None
    close_after: bool = False
    writer: asyncio.StreamWriter | None = None
    counted: bool = False


class _Unauthenticated(Exception):
    """A hello that does not authenticate; the text is for the server's log only."""


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def is_loopback(host: str) -> bool:
    """Whether listening on ``host`` is reachable from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _refused(seq: int | None, code: str, reason: str) -> dict[str, Any]:
    return {"type": "refused", "seq": seq, "code": code, "reason": reason}


class RigServer:
    """Protocol state around one actuator. ``outputs``: the emulated chips' output-pin duties
    (``None`` on hardware); ``log`` receives one line per event; ``key``: the shared key every
    hello must prove (``None``: no authentication); ``tls``: the server's TLS context (``None``:
    plain TCP); ``throttle``: the delay before each refusal to an address that keeps failing;
    ``hello_timeout_s``: how long a new connection has for its hello (and TLS handshake)."""

    def __init__(
        self,
        actuator: Actuator,
        *,
        sample_name: str,
        port_names: Sequence[str],
        watchdog_s: float,
        outputs: Callable[[], list[int]] | None = None,
        log: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
        key: bytes | None = None,
        tls: ssl.SSLContext | None = None,
        throttle: auth.FailureThrottle | None = None,
        hello_timeout_s: float = HELLO_TIMEOUT_S,
    ) -> None:
        self.actuator = actuator
        self.sample_name = sample_name
        self.port_names = list(port_names)
        self.watchdog_s = watchdog_s
        self._outputs = outputs
        self._log = log
        self.controller: _Conn | None = None
        self.session: str | None = None
        self.last_seq: int | None = None
        self.last_counts: list[int] | None = None
        self.watchdog_trips = 0
        self.stream_stalls = 0
        self.n_connections = 0
        self._watchdog: asyncio.TimerHandle | None = None
        self._stall: asyncio.TimerHandle | None = None  # armed by each stream frame (its stall_ms)
        self._open: dict[asyncio.Task[None], asyncio.StreamWriter] = {}
        self._key = key
        self.tls = tls
        self.throttle = throttle or auth.FailureThrottle()
        self.hello_timeout_s = hello_timeout_s
        self.refusals = 0
        self._pending: dict[str, int] = {}
        self._nonces = auth.NonceLog()

    # ----- safety ---------------------------------------------------------------------------
    def drive_safe(self, why: str) -> None:
        """Write the safe state; log (never raise) if the bus fails."""
        try:
            self.actuator.safe()
            self._log(f"metatwin rig: safe state ({why})")
        except Exception as exc:  # the last line of defence: keep serving, report loudly
            self._log(f"metatwin rig: FAILED to write the safe state ({why}): {exc}")

    def _feed_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        self._watchdog = asyncio.get_running_loop().call_later(self.watchdog_s, self._expire)

    def _stop_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    def _expire(self) -> None:
        self._watchdog = None
        if not self.actuator.is_safe:
            self.watchdog_trips += 1
            self.drive_safe(f"watchdog: no command for {self.watchdog_s * 1e3:.0f} ms")

    def _arm_stall(self, stall_s: float | None) -> None:
        """A stream frame holds at most ``stall_s`` (None: until the watchdog) without the next."""
        self._stop_stall()
        if stall_s is not None:
            self._stall = asyncio.get_running_loop().call_later(stall_s, self._stalled, stall_s)

    def _stop_stall(self) -> None:
        if self._stall is not None:
            self._stall.cancel()
            self._stall = None

    def _stalled(self, stall_s: float) -> None:
        self._stall = None
        if not self.actuator.is_safe:
            self.stream_stalls += 1
            self.drive_safe(f"stream stalled: no frame within {stall_s * 1e3:.0f} ms")

    # ----- messages -------------------------------------------------------------------------
    def _hello_fields(self, msg: dict[str, Any], server_nonce: bytes) -> tuple[str, str, bytes | None]:
        """The role, session and client nonce of a hello that authenticates; else ProtocolError
        (without a key: the reason goes to the client) or _Unauthenticated (with a key: the reason
        goes to the log only)."""
        bad = _Unauthenticated if self._key is not None else ProtocolError
        if msg.get("type") != "hello":
            raise bad(f"the first message is {str(msg.get('type'))[:32]!r}, not hello")
        version, role, session = msg.get("version"), msg.get("role"), msg.get("session", "")
        if isinstance(version, bool) or not isinstance(version, int) or version != protocol.VERSION:
            raise bad(f"protocol version {str(version)[:16]!r} not supported; this server speaks {protocol.VERSION}")
        if not isinstance(role, str) or role not in protocol.ROLES:
            raise bad(f"'role' must be one of {', '.join(protocol.ROLES)}, got {str(role)[:32]!r}")
        if not isinstance(session, str) or len(session) > MAX_SESSION_CHARS:
            raise bad(f"'session' must be a string of at most {MAX_SESSION_CHARS} characters")
        if self._key is None:
            return role, session, None
        if "proof" not in msg:
            raise _Unauthenticated("hello without a proof")
        client_nonce = auth.from_hex(msg.get("nonce"), auth.NONCE_BYTES)
        if client_nonce is None:
            raise _Unauthenticated(f"malformed hello: 'nonce' must be {2 * auth.NONCE_BYTES} hex digits")
        if client_nonce in self._nonces:
            raise _Unauthenticated("replayed hello (its client nonce opened an earlier connection)")
        expected = auth.proof(self._key, "client", protocol.VERSION, server_nonce, client_nonce, role, session)
        if not auth.proofs_match(expected, msg.get("proof")):
            raise _Unauthenticated(f"wrong proof for role {role!r} (another key, another role or session, "
                                   "or another connection's challenge)")
        return role, session, client_nonce

    def _welcome(self, conn: _Conn, role: str, session: str) -> dict[str, Any]:
        if role == "controller":
            old = self.controller
            if old is not None and session and session == self.session:
                # the same client reconnecting while its old connection looks alive (a half-open
                # link: no FIN after a network drop): the new connection takes over, state kept
                self._log(f"metatwin rig: controller session {session!r} moved from {old.peer} to {conn.peer}")
                old.close_after = True
                if old.writer is not None:
                    old.writer.close()
            elif old is not None:
                conn.close_after = True
                return _refused(None, "state", f"another controller is connected ({old.peer})")
            self.controller = conn
            if session != self.session:
                self.session, self.last_seq, self.last_counts = session, None, None
        self._log(f"metatwin rig: {role} {conn.peer} connected at {_utc_now()} (session {session!r}"
                  f"{', key proven' if self._key is not None else ''})")
        conn.role = role
        amp, lim = self.actuator.amp, self.actuator.limits
        return {
            "type": "welcome", "version": protocol.VERSION, "role": role, "sample": self.sample_name,
            "n_ports": self.actuator.n_ports, "port_names": self.port_names,
            "volts_min": amp.volts_min.tolist(), "volts_max": amp.volts_max.tolist(),
            "limits": {"min_volts": lim.min_volts, "max_volts": lim.max_volts,
                       "max_current_ma": lim.max_current_ma},
            "watchdog_ms": self.watchdog_s * 1e3, "emulated": self._outputs is not None,
            "last_seq": self.last_seq if role == "controller" else None, "stream": True, "proof": None,
        }

    def _log_refusal(self, conn: _Conn, why: str) -> None:
        self.refusals += 1
        self._log(f"metatwin rig: refused {conn.peer} at {_utc_now()}: {why}")

    async def _handshake(self, conn: _Conn, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        """Challenge, hello, welcome; True when the connection may go on."""
        host = conn.host
        if sum(self._pending.values()) >= MAX_PENDING or self._pending.get(host, 0) >= MAX_PENDING_PER_HOST:
            self._log_refusal(conn, f"too many unfinished hellos (at most {MAX_PENDING_PER_HOST} from one "
                                    f"address, {MAX_PENDING} in all); closed without a reply")
            return False
        self._pending[host] = self._pending.get(host, 0) + 1
        try:
            nonce = auth.new_nonce()
            await self._send(writer, {"type": "challenge", "version": protocol.VERSION,
                                      "auth": AUTH_NAME if self._key is not None else "none", "nonce": nonce.hex()})
            try:
                body = await asyncio.wait_for(protocol.read_frame(reader), self.hello_timeout_s)
                if body is None:
                    self._log(f"metatwin rig: {conn.peer} closed at {_utc_now()} before its hello")
                    return False
                role, session, client_nonce = self._hello_fields(protocol.decode(body), nonce)
            except (TimeoutError, ProtocolError, _Unauthenticated) as exc:
                why = f"no hello within {self.hello_timeout_s:g} s" if isinstance(exc, TimeoutError) else str(exc)
                if self._key is None:
                    self._log_refusal(conn, why)
                    await self._send(writer, _refused(None, "protocol", why))
                    return False
                count, delay_s = self.throttle.failed(host)
                self._log_refusal(conn, f"{why} (failure {count} from {host}; the refusal waits {delay_s:.2f} s)")
                await asyncio.sleep(delay_s)  # this connection only: the server goes on serving the others
                await self._send(writer, dict(protocol.AUTH_REFUSAL))
                return False
            if self.n_connections >= MAX_CONNECTIONS:
                await self._send(writer, _refused(None, "state", f"at most {MAX_CONNECTIONS} connections"))
                return False
            reply = self._welcome(conn, role, session)
            if reply["type"] != "welcome":
                self._log_refusal(conn, f"{role}: {reply['reason']}")
                await self._send(writer, reply)
                return False
            if self._key is not None and client_nonce is not None:
                self._nonces.add(client_nonce)
                reply["proof"] = auth.proof(self._key, "server", protocol.VERSION, nonce, client_nonce, role, session)
            self.n_connections += 1
            conn.counted = True
            await self._send(writer, reply)
            return True
        finally:
            left = self._pending.get(host, 0) - 1
            if left > 0:
                self._pending[host] = left
            else:
                self._pending.pop(host, None)

    def _outputs_now(self) -> list[int] | None:
        return None if self._outputs is None else self._outputs()

    def _command(self, seq: int, counts: list[int]) -> dict[str, Any]:
        if self.last_seq is not None and seq < self.last_seq:
            return _refused(seq, "state", f"seq {seq} is older than the last command ({self.last_seq})")
        repeat = seq == self.last_seq
        if repeat and counts != self.last_counts:
            return _refused(seq, "state", f"seq {seq} was already used for a different command")
        if not repeat or self.actuator.counts != counts:
            applied = self.actuator.apply_counts(counts)
        else:
            applied = self.actuator.amp.to_volts(counts)
        self.last_seq, self.last_counts = seq, list(counts)
        return {"type": "ack", "seq": seq, "volts": applied.tolist(), "counts": counts,
                "outputs": self._outputs_now(), "repeat": repeat}

    def _dispatch(self, conn: _Conn, msg: dict[str, Any]) -> dict[str, Any]:
        kind = msg["type"]
        if kind == "hello":
            raise ProtocolError("hello was already received on this connection")
        if conn is self.controller:
            self._feed_watchdog()
        if kind == "ping":
            mine = conn is self.controller
            holding = mine and self.last_counts is not None and self.actuator.counts == self.last_counts
            return {"type": "pong", "seq": self.last_seq if mine else None, "safe": self.actuator.is_safe,
                    "holding": holding}
        if kind == "status":
            counts = self.actuator.read_counts()
            return {"type": "status", "seq": self.last_seq, "safe": self.actuator.is_safe,
                    "counts": counts, "volts": self.actuator.amp.to_volts(counts).tolist(),
                    "outputs": self._outputs_now(), "controller": self.controller is not None,
                    "watchdog_trips": self.watchdog_trips, "stream_stalls": self.stream_stalls}
        if kind in ("set", "safe", "stream"):
            if conn is not self.controller:
                return _refused(protocol.peek_seq(msg), "state", "only the controller may actuate")
            seq = protocol.get_seq(msg)
            if kind == "safe":
                self._stop_stall()
                return self._command(seq, list(self.actuator.safe_counts))
            volts = protocol.get_volts(msg, self.actuator.n_ports)
            if kind == "set":
                self._stop_stall()
                return self._command(seq, self.actuator.plan(volts))
            stall_s = protocol.get_stall_s(msg, self.watchdog_s)
            reply = self._command(seq, self.actuator.plan(volts))
            if reply["type"] == "ack":
                reply["t_s"] = time.monotonic()
                self._arm_stall(stall_s)
            return reply
        raise ProtocolError(f"unknown message type {kind[:32]!r}; expected hello, set, stream, safe, ping or status")

    # ----- connections ----------------------------------------------------------------------
    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Serve one connection: the challenge and hello, then messages until it closes or breaks
        the framing."""
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            _keepalive(sock)  # a controller that vanished without a FIN still frees its slot
        peer = writer.get_extra_info("peername")
        conn = _Conn(peer=f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer),
                     host=str(peer[0]) if isinstance(peer, tuple) else str(peer), writer=writer)
        task = asyncio.current_task()
        if task is not None:
            self._open[task] = writer
        try:
            if not await self._handshake(conn, reader, writer):
                return
            while not conn.close_after:
                try:
                    body = await protocol.read_frame(reader)
                except ProtocolError as exc:
                    await self._send(writer, _refused(None, "protocol", str(exc)))
                    break
                if body is None:
                    break
                msg: dict[str, Any] = {}
                try:
                    msg = protocol.decode(body)
                    reply = self._dispatch(conn, msg)
                except ProtocolError as exc:
                    reply = _refused(protocol.peek_seq(msg), "protocol", str(exc))
                except LimitError as exc:
                    reply = _refused(protocol.peek_seq(msg), "limit", str(exc))
                except DeviceError as exc:
                    self.drive_safe(f"device error: {exc}")
                    reply = _refused(protocol.peek_seq(msg), "device", str(exc))
                await self._send(writer, reply)
        except (ConnectionError, OSError):
            pass
        except Exception as exc:  # any other failure: safe state, drop the connection, keep serving
            self._log(f"metatwin rig: error on {conn.peer}: {type(exc).__name__}: {exc}")
            self.drive_safe("exception")
        finally:
            if conn.counted:
                self.n_connections -= 1
            if task is not None:
                self._open.pop(task, None)
            if conn is self.controller:
                self.controller = None
                self._stop_watchdog()
                self._stop_stall()
                self.drive_safe(f"controller {conn.peer} disconnected")
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def describe_access(self, host: str) -> str:
        """Who may connect, in a few words, for the start-up line."""
        tls = ", TLS" if self.tls is not None else ""
        if self._key is not None:
            return f"key required{tls}"
        if is_loopback(host):
            return f"no key: loopback only{tls}"
        return f"NO KEY (--insecure): anyone who reaches {host} can drive the bench{tls}"

    def describe_safe(self) -> str:
        """One line: the configured safe state (counts and the port volts they give)."""
        counts = sorted(set(self.actuator.safe_counts))
        volts = self.actuator.amp.safe_volts()
        return (f"safe state: count {'/'.join(map(str, counts))} on every channel -> "
                f"{volts.min():.3f}..{volts.max():.3f} V on the ports")

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, message: dict[str, Any]) -> None:
        writer.write(protocol.encode(message))  # one write per frame
        await writer.drain()

    async def serve(self, host: str, port: int, stop: asyncio.Event, announce: Callable[[str], None]) -> None:
        """Listen on ``host:port`` until ``stop`` is set; the safe state is written on the way out."""
        try:
            try:
                server = await asyncio.start_server(
                    self.handle, host, port, reuse_address=True, ssl=self.tls,
                    ssl_handshake_timeout=self.hello_timeout_s if self.tls is not None else None)
            except OSError as exc:
                raise DeviceError(f"cannot listen on {host}:{port} ({exc.strerror or exc})") from None
            bound = server.sockets[0].getsockname()
            access = self.describe_access(host)
            announce(f"metatwin rig: listening on {bound[0]}:{bound[1]} ({self.sample_name}, "
                     f"{'emulated PCA9685' if self._outputs is not None else 'PCA9685 on i2c'}, "
                     f"watchdog {self.watchdog_s * 1e3:.0f} ms; {access})")
            if self._key is None and not is_loopback(host):
                self._log(f"metatwin rig: WARNING: {access}")
            self._log(f"metatwin rig: {self.describe_safe()}")
            async with server:
                await stop.wait()
                server.close()
                for writer in list(self._open.values()):
                    writer.close()  # handlers see the end of stream and clean up
                if self._open:
                    await asyncio.wait(list(self._open), timeout=2.0)
        finally:
            self._stop_watchdog()
            self._stop_stall()
            self.drive_safe("server exit")


# ----- command line -------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``metatwin rig serve``."""
    parser.add_argument("--bind", default="127.0.0.1:8765", metavar="HOST:PORT",
                        help="address to listen on (port 0: any free port; default 127.0.0.1:8765; "
                             "any address but loopback needs --key)")
    parser.add_argument("--key", default=None, metavar="FILE",
                        help="rig key (metatwin rig keygen FILE; '-': read it from stdin): every "
                             "connection must prove it holds this key")
    parser.add_argument("--tls", nargs=2, default=None, metavar=("CERT", "KEY"),
                        help="wrap the link in TLS with this certificate and private key (PEM)")
    parser.add_argument("--insecure", action="store_true",
                        help="allow listening beyond loopback without --key (announced at every start)")
    parser.add_argument("--watchdog-ms", type=float, default=1000.0, metavar="N",
                        help="drive the safe state when the controller is silent this long (default 1000)")
    parser.add_argument("--emulate", action="store_true", help="emulated PCA9685 chips instead of /dev/i2c-1")
    parser.add_argument("--sample", default="4x4", help="sample preset: port count and current limits "
                                                        "(default 4x4)")
    parser.add_argument("--calibration", default=None, metavar="FILE",
                        help="rig calibration TOML (default: rig/calibration.toml shipped with metatwin)")
    parser.add_argument("--state-file", default=None, metavar="PATH",
                        help="with --emulate: rewrite this JSON file with the emulated chips' state "
                             "after every I2C write (for tests and monitoring)")
    parser.add_argument("--i2c-bus", type=int, default=1, metavar="N",
                        help="I2C bus number (default 1: /dev/i2c-1)")
    parser.add_argument("--min-volts", type=float, default=Limits.min_volts, help="lowest port volts (V)")
    parser.add_argument("--max-volts", type=float, default=Limits.max_volts, help="highest port volts (V)")
    parser.add_argument("--max-current-ma", type=float, default=Limits.max_current_ma,
                        help="beam current limit (mA)")


@dataclass(frozen=True)
class ServerConfig:
    """What ``metatwin rig serve`` serves: listen on ``bind`` (HOST:PORT, port 0: any free one),
    drive the safe state after ``watchdog_ms`` (ms) of controller silence, on the PCA9685 chips of
    I2C bus ``i2c_bus`` or emulated ones (``emulate``; ``state_file``: rewrite this JSON with the
    emulated chips' state after every write), for ``sample`` (port count and current limits) with
    the rig ``calibration`` TOML (None: the shipped file) and the drive ``limits``. ``key_file``:
    the rig key every connection must prove (``"-"``: read from stdin; None: no key, which
    allows only a loopback ``bind`` unless ``insecure``); ``tls``: (certificate, private key)
    PEM files for TLS (None: plain TCP)."""

    bind: str = "127.0.0.1:8765"
    watchdog_ms: float = 1000.0
    emulate: bool = False
    sample: str = "4x4"
    calibration: str | None = None
    state_file: str | None = None
    i2c_bus: int = 1
    limits: Limits = Limits()  # noqa: RUF009 (frozen dataclass)
    key_file: str | None = None
    tls: tuple[str, str] | None = None
    insecure: bool = False


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    """The :class:`ServerConfig` of parsed :func:`add_arguments` flags."""
    return ServerConfig(args.bind, args.watchdog_ms, args.emulate, args.sample, args.calibration, args.state_file,
                        args.i2c_bus, Limits(args.min_volts, args.max_volts, args.max_current_ma),
                        args.key, tuple(args.tls) if args.tls else None, args.insecure)


def access_of(config: ServerConfig, host: str) -> tuple[bytes | None, ssl.SSLContext | None]:
    """The key and TLS context of ``config``, checked: a ``host`` beyond loopback needs a key
    (or ``insecure``). Raises ConfigError before anything is opened."""
    from metatwin.core.errors import ConfigError

    if config.insecure and config.key_file is not None:
        raise ConfigError("--insecure and --key: --insecure only allows a server without a key; drop one")
    if config.key_file is None and not is_loopback(host) and not config.insecure:
        raise ConfigError(f"--bind {config.bind} listens beyond this machine without a key: make one with "
                          "`metatwin rig keygen FILE` and pass --key FILE (or --insecure)")
    key = None
    if config.key_file == "-":
        key = auth.parse_key(sys.stdin.readline(), "--key - (stdin)")
    elif config.key_file is not None:
        key = auth.load_key(config.key_file)
    tls = None
    if config.tls is not None:
        from metatwin.rig.tls import server_context

        tls = server_context(*config.tls)
    return key, tls


def serve(config: ServerConfig, announce: Callable[[str], None] | None = None) -> int:
    """Build the actuator of ``config`` and serve until SIGTERM/SIGINT/SIGHUP; ``announce`` gets the
    start-up lines (default: stdout). Returns the exit code (0)."""
    import smbus2

    from metatwin.core.errors import ConfigError
    from metatwin.core.network import build_network
    from metatwin.core.samples import get_sample
    from metatwin.rig.amplifier import load_config
    from metatwin.rig.emulator import EmulatedI2C

    if not config.watchdog_ms > 0:
        raise ConfigError(f"--watchdog-ms must be positive, got {config.watchdog_ms}")
    limits = config.limits
    host, port = protocol.parse_host_port(config.bind)
    key, tls = access_of(config, host)
    sample = get_sample(config.sample)
    network = build_network(sample)
    calibration = load_config(config.calibration)
    chips = calibration.chips_for(sample.n_ports)
    emulator = EmulatedI2C(chips) if config.emulate else None
    if config.state_file is not None:
        if emulator is None:
            raise ConfigError("--state-file needs --emulate (it reports the emulated chips' state)")
        emulator.on_change = _state_writer(Path(config.state_file))
    try:
        bus = emulator.smbus() if emulator is not None else smbus2.SMBus(config.i2c_bus)
    except OSError as exc:
        raise DeviceError(f"cannot open /dev/i2c-{config.i2c_bus}: {exc.strerror}; use --emulate without "
                          "hardware") from None
    try:
        with Actuator(bus, calibration, sample.n_ports, limits, network.current_matrix) as actuator:
            server = RigServer(actuator, sample_name=sample.name, port_names=sample.port_names,
                               watchdog_s=config.watchdog_ms / 1e3,
                               outputs=emulator.output_counts if emulator is not None else None,
                               key=key, tls=tls)
            asyncio.run(_main(server, host, port, announce or (lambda s: print(s, flush=True))))
    finally:
        bus.close()
        if emulator is not None:
            emulator.close()
    return 0


def _keepalive(sock: socket.socket, idle_s: int = 5, interval_s: int = 2, probes: int = 3) -> None:
    """TCP keepalive (Linux options where available): a dead peer is detected in ~11 s."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (("TCP_KEEPIDLE", idle_s), ("TCP_KEEPINTVL", interval_s), ("TCP_KEEPCNT", probes)):
        if hasattr(socket, name):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)


def emulator_state(bus: EmulatedI2C) -> dict[str, Any]:
    """The emulated chips' state: ``channels`` (counts as programmed), ``outputs`` (output-pin
    duties), ``chips`` (per address: MODE1, MODE2, PRE_SCALE, running) and ``t_s`` (monotonic s)."""
    from metatwin.rig import pca9685 as reg

    with bus.lock:
        return {
            "channels": [c for chip in bus.chips.values() for c in chip.channel_counts()],
            "outputs": [c for chip in bus.chips.values() for c in chip.output_counts()],
            "chips": {f"0x{a:02x}": {"mode1": m.regs[reg.MODE1], "mode2": m.regs[reg.MODE2],
                                     "prescale": m.regs[reg.PRE_SCALE], "running": m.running}
                      for a, m in bus.chips.items()},
            "t_s": time.monotonic(),
        }


def _state_writer(path: Path) -> Callable[[EmulatedI2C], None]:
    """A callback that rewrites ``path`` atomically with :func:`emulator_state` (JSON)."""
    tmp = path.with_name(path.name + ".tmp")

    def write(bus: EmulatedI2C) -> None:
        tmp.write_text(json.dumps(emulator_state(bus)))
        os.replace(tmp, path)

    return write


async def _main(server: RigServer, host: str, port: int, announce: Callable[[str], None]) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    await server.serve(host, port, stop, announce)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m metatwin.rig.server``: the same flags as ``metatwin rig serve``."""
    parser = argparse.ArgumentParser(prog="python -m metatwin.rig.server", description="metatwin rig server")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return serve(config_from_args(args))
    except MetatwinError as exc:
        print(f"metatwin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
