"""The rig link: framed JSON messages between the control computer and the Pi server.

A frame is a 4-byte big-endian body length followed by a UTF-8 JSON object (``allow_nan`` off),
sent in one write. Bodies longer than :data:`MAX_FRAME_BYTES` (or empty) are a protocol error:
the server answers with a refusal and closes, since it cannot resynchronise. With TLS
(:mod:`metatwin.rig.tls`) the same frames travel inside the TLS stream.

The opening (:mod:`metatwin.rig.auth` has the proofs):

- server -> client, at once: ``challenge`` ``{version, auth: "hmac-sha256"|"none", nonce}`` (the
  server nonce, 64 hex digits).
- client -> server: ``hello`` ``{version, role: "controller"|"monitor", session: str, nonce,
  proof}`` (the client nonce and the client's proof; both left out where ``auth`` is ``"none"``).
- server -> client: ``welcome`` ``{version, role, sample, n_ports, port_names, volts_min,
  volts_max, limits, watchdog_ms, emulated, last_seq, stream, proof}`` (the server's proof, ``null``
  without a key), or a refusal and the end of the connection. A hello that does not
  authenticate (wrong key, no proof, a replay, anything malformed) always gets the same
  :data:`AUTH_REFUSAL`. One controller at a time (a hello with the current controller's own
  non-empty session takes the slot over: the same client after a half-open link); monitors may
  only read.

Then, client -> server:

- ``set`` ``{seq: int >= 0, volts: [P numbers]}`` -> ``ack`` ``{seq, volts, counts, outputs,
  repeat}``: the quantised volts and the channel counts written (and, with an emulated chip, the
  output-pin duties). A repeated ``seq`` with the same command is acknowledged again (and
  re-written if the rig went safe meanwhile), never applied twice differently.
- ``stream`` ``{seq, volts, stall_ms}`` -> ``ack`` ``{..., t_s}``: one frame of a schedule the
  controller streams at its frame rate, applied as ``set`` (and acknowledged with ``t_s``, the
  server's monotonic time of the write, s). ``stall_ms`` (optional, a positive number of ms up to
  the watchdog's) is how long the frame may hold: when neither the next frame nor a ``set`` or
  ``safe`` has come by then, the server writes the safe state (a stalled stream); the watchdog
  stays armed as for every message. The welcome's ``stream: true`` says the server takes them.
- ``safe`` ``{seq}`` -> ``ack`` of the safe state. ``ping`` -> ``pong`` ``{seq, safe, holding}``.
- ``status`` -> ``status`` ``{seq, safe, counts, volts, outputs, controller, watchdog_trips,
  stream_stalls}``; ``counts`` are read back from the chips' registers.

Anything malformed or out of range gets ``refused`` ``{seq, code, reason}`` with ``code`` one of
``protocol``, ``limit``, ``state``, ``device``, ``auth``, and actuates nothing.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import struct
from typing import Any

from metatwin.core.errors import DeviceError

VERSION = 2
MAX_FRAME_BYTES = 64 * 1024
HEADER = struct.Struct(">I")
ROLES = ("controller", "monitor")
AUTH_REFUSAL = {"type": "refused", "seq": None, "code": "auth", "reason": "authentication failed"}


class ProtocolError(Exception):
    """A frame or message that breaks the protocol (its text is the refusal reason)."""


def encode(message: dict[str, Any]) -> bytes:
    """One frame (header + body) for ``message``."""
    body = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
    if len(body) > MAX_FRAME_BYTES:
        raise ProtocolError(f"message of {len(body)} bytes exceeds the {MAX_FRAME_BYTES}-byte frame limit")
    return HEADER.pack(len(body)) + body


def _no_constants(name: str) -> Any:
    raise ProtocolError(f"{name} is not allowed (numbers must be finite)")


def decode(body: bytes) -> dict[str, Any]:
    """The message of a frame body: a JSON object with a string ``type``."""
    try:
        message = json.loads(body.decode("utf-8"), parse_constant=_no_constants)
    except ProtocolError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: JSON errors, huge ints
        raise ProtocolError(f"frame body is not UTF-8 JSON ({type(exc).__name__})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"message must be a JSON object, got {type(message).__name__}")
    kind = message.get("type")
    if not isinstance(kind, str):
        raise ProtocolError("message has no string 'type'")
    return message


def check_length(length: int) -> int:
    """``length`` if it is a valid frame body length (1..MAX_FRAME_BYTES), else ProtocolError."""
    if not 0 < length <= MAX_FRAME_BYTES:
        raise ProtocolError(f"frame length {length} outside 1..{MAX_FRAME_BYTES} bytes")
    return length


async def read_frame(reader: asyncio.StreamReader) -> bytes | None:
    """The next frame body, or ``None`` at a clean end of stream between frames."""
    try:
        header = await reader.readexactly(HEADER.size)
    except asyncio.IncompleteReadError as exc:
        if exc.partial:
            raise ProtocolError("stream ended inside a frame header") from None
        return None
    length = check_length(HEADER.unpack(header)[0])
    try:
        return await reader.readexactly(length)
    except asyncio.IncompleteReadError:
        raise ProtocolError(f"stream ended inside a {length}-byte frame") from None


def recv_exactly(sock: socket.socket, n: int) -> bytes:
    """``n`` bytes from a blocking socket (its timeout applies); DeviceError on end of stream."""
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise DeviceError("rig link: the server closed the connection")
        buf += chunk
    return bytes(buf)


def recv_message(sock: socket.socket) -> dict[str, Any]:
    """One message from a blocking socket."""
    length = HEADER.unpack(recv_exactly(sock, HEADER.size))[0]
    try:
        check_length(length)
        return decode(recv_exactly(sock, length))
    except ProtocolError as exc:
        raise DeviceError(f"rig link: bad frame from the server: {exc}") from None


def send_message(sock: socket.socket, message: dict[str, Any]) -> None:
    """One frame in one write."""
    sock.sendall(encode(message))


def get_seq(message: dict[str, Any]) -> int:
    """The message's ``seq``: an int >= 0 (not a bool)."""
    seq = message.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0 or seq >= 2**63:
        raise ProtocolError(f"'seq' must be an integer in 0..2**63-1, got {seq!r}")
    return seq


def get_volts(message: dict[str, Any], n_ports: int) -> list[float]:
    """The message's ``volts``: a list of ``n_ports`` finite numbers (V)."""
    volts = message.get("volts")
    if not isinstance(volts, list):
        raise ProtocolError(f"'volts' must be a list of {n_ports} numbers, got {type(volts).__name__}")
    if len(volts) != n_ports:
        raise ProtocolError(f"'volts' must hold {n_ports} port voltages, got {len(volts)}")
    out = []
    for i, v in enumerate(volts):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ProtocolError(f"'volts'[{i}] must be a number, got {type(v).__name__}")
        try:
            f = float(v)
        except OverflowError:
            raise ProtocolError(f"'volts'[{i}] is too large") from None
        if not math.isfinite(f):
            raise ProtocolError(f"'volts'[{i}] must be finite, got {v!r}")
        out.append(f)
    return out


def get_stall_s(message: dict[str, Any], watchdog_s: float) -> float | None:
    """A ``stream`` message's ``stall_ms`` in s (None when absent): a positive finite number of
    ms, at most the watchdog's ``watchdog_s``."""
    if message.get("stall_ms") is None:
        return None
    raw = message["stall_ms"]
    try:
        stall = float(raw) if isinstance(raw, int | float) and not isinstance(raw, bool) else math.nan
    except OverflowError:
        stall = math.inf
    if not (math.isfinite(stall) and stall > 0):
        raise ProtocolError(f"'stall_ms' must be a positive number of ms, got {str(raw)[:32]}")
    if stall > watchdog_s * 1e3 + 1e-9:
        raise ProtocolError(f"'stall_ms' = {stall:g} exceeds the watchdog's {watchdog_s * 1e3:g} ms")
    return stall / 1e3


def peek_seq(message: dict[str, Any]) -> int | None:
    """``seq`` if the message carries a valid one (for refusals), else ``None``."""
    try:
        return get_seq(message)
    except ProtocolError:
        return None


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) into a host and a port number (0 = any free port)."""
    from metatwin.core.errors import ConfigError

    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"address '{text}': expected HOST:PORT, e.g. 127.0.0.1:8765")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"address '{text}': port must be a number in 0..65535")
    return host, int(port)
