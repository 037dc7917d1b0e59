"""The rig link's shared key and its challenge-response proofs (standard library only).

A rig has one random 256-bit key (:func:`new_key`, written by ``metatwin rig keygen FILE`` as 64 hex
digits in a file of mode 0600). The key never crosses the wire. On every connection:

1. the server sends ``challenge {version, auth, nonce: server nonce}`` (32 fresh random bytes);
2. the client answers ``hello {version, role, session, nonce: client nonce, proof}`` where
   ``proof = HMAC-SHA256(key, "client" | version | server nonce | client nonce | role | session)``;
3. the server checks the proof and answers ``welcome {..., proof}`` with
   ``HMAC-SHA256(key, "server" | ...)`` over the same fields, which the client checks in turn.

The server nonce makes a recorded hello worthless on a later connection, the client nonce makes a
recorded welcome worthless to a fake server, the role and session inside the MAC stop a monitor's
proof from opening a controller, and the side label keeps either proof from being reflected as
the other. Fields are length-prefixed, so no two field lists give the same MAC input.

:class:`FailureThrottle` grows the delay before each refusal sent to one address; :class:`NonceLog`
remembers the client nonces of accepted hellos so that the server's log can name a replay.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from metatwin.core.errors import ConfigError

__all__ = [
    "KEY_BYTES", "NONCE_BYTES", "FailureThrottle", "NonceLog", "from_hex", "load_key", "new_key",
    "new_nonce", "parse_key", "proof", "proofs_match", "write_key",
]

KEY_BYTES = 32
NONCE_BYTES = 32
LABEL = b"metatwin-rig"
SIDES = ("client", "server")


def new_key() -> bytes:
    """A fresh random 256-bit key."""
    return secrets.token_bytes(KEY_BYTES)


def new_nonce() -> bytes:
    """A fresh random 256-bit nonce."""
    return secrets.token_bytes(NONCE_BYTES)


def from_hex(text: object, n_bytes: int) -> bytes | None:
    """``text`` decoded if it is a string of exactly ``2 * n_bytes`` hex digits, else ``None``."""
    if not isinstance(text, str) or len(text) != 2 * n_bytes:
        return None
    try:
        return bytes.fromhex(text)
    except ValueError:
        return None


def proof(key: bytes, side: str, version: int, server_nonce: bytes, client_nonce: bytes, role: str,
          session: str) -> str:
    """The hex HMAC-SHA256 by which ``side`` ("client" or "server") shows it holds ``key``."""
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    fields = (LABEL, side.encode(), str(version).encode(), server_nonce, client_nonce, role.encode("utf-8"),
              session.encode("utf-8"))
    message = b"".join(struct.pack(">I", len(f)) + f for f in fields)
    return hmac.new(key, message, hashlib.sha256).hexdigest()


def proofs_match(expected: str, given: object) -> bool:
    """Whether ``given`` is the hex proof ``expected`` (constant-time comparison)."""
    return isinstance(given, str) and hmac.compare_digest(expected.encode(), given.encode("utf-8", "replace"))


# ----- key files ------------------------------------------------------------------------------
def parse_key(text: str, source: str) -> bytes:
    """The key in ``text`` (hex digits, surrounding white space ignored); ``source`` names it in errors."""
    digits = text.strip()
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        key = b""
    if len(key) < KEY_BYTES or not digits:
        raise ConfigError(f"{source}: expected a rig key of at least {2 * KEY_BYTES} hex digits "
                          "(make one with `metatwin rig keygen FILE`)")
    return key


def load_key(path: str | Path) -> bytes:
    """The key in file ``path``; refused when missing, malformed, or readable by other users."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"rig key {p}: no such file (make one with `metatwin rig keygen {p}`)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"rig key {p}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"rig key {p}: other users may read it (mode {stat.S_IMODE(mode):04o}); "
                          f"expected 0600: chmod 600 {p}")
    return parse_key(text, f"rig key {p}")


def write_key(path: str | Path, key: bytes, *, force: bool = False) -> Path:
    """Write ``key`` as hex to ``path`` with mode 0600; an existing file is refused unless ``force``
    (then replaced atomically, so the new file has mode 0600 whatever the old one had)."""
    p = Path(path)
    if not p.parent.is_dir():
        raise ConfigError(f"rig key {p}: folder {p.parent} does not exist")
    text = key.hex() + "\n"
    if not force:
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            raise ConfigError(f"rig key {p}: the file exists; pass --force to replace it") from None
        except OSError as exc:
            raise ConfigError(f"rig key {p}: cannot create ({exc.strerror})") from None
        with os.fdopen(fd, "w") as f:
            f.write(text)
        return p
    tmp = p.with_name(f".{p.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, p)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"rig key {p}: cannot write ({exc.strerror})") from None
    return p


# ----- the server's memory of failures and nonces ------------------------------------------------
@dataclass
class FailureThrottle:
    """Per-address delay before a refusal: ``base_s`` for the first failure, doubling with each
    further one, at most ``cap_s``; an address without a failure for ``forget_s`` starts again.
    At most ``max_hosts`` addresses are remembered (the oldest is forgotten first). Accepted
    hellos are never delayed: only the refusal waits."""

    base_s: float = 0.25
    cap_s: float = 4.0
    forget_s: float = 600.0
    max_hosts: int = 4096
    clock: Callable[[], float] = time.monotonic
    _hosts: OrderedDict[str, tuple[int, float]] = field(default_factory=OrderedDict, repr=False)

    def failed(self, host: str) -> tuple[int, float]:
        """Record a failure from ``host``; return its count in the current run and the delay (s)."""
        now = self.clock()
        count, last = self._hosts.pop(host, (0, now))
        if now - last > self.forget_s:
            count = 0
        count += 1
        self._hosts[host] = (count, now)
        while len(self._hosts) > self.max_hosts:
            self._hosts.popitem(last=False)
        return count, min(self.base_s * 2.0 ** (count - 1), self.cap_s)


class NonceLog:
    """The last ``size`` client nonces of accepted hellos."""

    def __init__(self, size: int = 4096) -> None:
        self._order: deque[bytes] = deque()
        self._set: set[bytes] = set()
        self.size = size

    def __contains__(self, nonce: bytes) -> bool:
        return nonce in self._set

    def add(self, nonce: bytes) -> None:
        if nonce in self._set:
            return
        self._order.append(nonce)
        self._set.add(nonce)
        while len(self._order) > self.size:
            self._set.discard(self._order.popleft())
