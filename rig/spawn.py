"""Start the rig server as a separate process (for HIL, the benchmark and tests).

:func:`start_server` runs ``python -m metatwin.rig.server --bind HOST:0 ...``, waits for its ``listening on``
line to learn the port, and returns a :class:`ServerProcess` context manager that stops it with
SIGTERM (the server then writes the safe state) and kills it if it does not exit in time. By
default the server gets a fresh random key through its stdin (``--key -``: the key is never
written to a file), which :attr:`ServerProcess.key` holds for the clients.
"""

from __future__ import annotations

import json
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from metatwin.core.backend import Limits
from metatwin.core.errors import DeviceError
from metatwin.rig import auth

_LISTENING = re.compile(r"listening on (\S+):(\d+)")


@dataclass
class ServerProcess:
    """A running server: ``host``/``port`` it listens on, its :class:`subprocess.Popen`, and
    ``key``, the rig key its clients must prove (None: a server without a key)."""

    proc: subprocess.Popen[str]
    host: str
    port: int
    state_file: Path | None = None
    key: bytes | None = None

    def state(self) -> dict[str, Any]:
        """The emulated chips' state as the server last wrote it (see :func:`metatwin.rig.server.emulator_state`)."""
        if self.state_file is None:
            raise DeviceError("rig server was started without a state file")
        for _ in range(50):  # the file is replaced atomically; retry only a vanishing race on start-up
            try:
                return dict(json.loads(self.state_file.read_text()))
            except (FileNotFoundError, json.JSONDecodeError):
                time.sleep(0.01)
        raise DeviceError(f"{self.state_file}: no readable rig state")

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL; return the exit code. Idempotent."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(self.proc.returncode)

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def server_command(
    sample_name: str,
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    watchdog_ms: float = 1000.0,
    emulate: bool = True,
    calibration: str | None = None,
    limits: Limits = Limits(),  # noqa: B008 (frozen dataclass)
    python: str = sys.executable,
    key_from_stdin: bool = False,
    tls: tuple[str, str] | None = None,
) -> list[str]:
    """The argv of a server process (``key_from_stdin``: ``--key -``; ``tls``: certificate and
    private key files for ``--tls``)."""
    cmd = [python, "-m", "metatwin.rig.server", "--bind", f"{host}:{port}", "--sample", sample_name,
           "--watchdog-ms", repr(float(watchdog_ms)), "--min-volts", repr(limits.min_volts),
           "--max-volts", repr(limits.max_volts), "--max-current-ma", repr(limits.max_current_ma)]
    if emulate:
        cmd.append("--emulate")
    if key_from_stdin:
        cmd += ["--key", "-"]
    if tls is not None:
        cmd += ["--tls", str(tls[0]), str(tls[1])]
    if calibration is not None:
        cmd += ["--calibration", str(calibration)]
    return cmd


def start_server(
    sample_name: str,
    *,
    host: str = "127.0.0.1",
    watchdog_ms: float = 1000.0,
    emulate: bool = True,
    calibration: str | None = None,
    limits: Limits = Limits(),  # noqa: B008 (frozen dataclass)
    stderr: IO[Any] | int | None = None,
    ready_timeout_s: float = 30.0,
    state_file: str | Path | None = None,
    extra_args: Sequence[str] = (),
    key: bytes | None = None,
    authenticate: bool = True,
    tls: tuple[str, str] | None = None,
) -> ServerProcess:
    """Start a server on ``host`` (an ephemeral port) and wait until it listens.

    ``state_file``: with ``emulate``, the server rewrites this JSON file after every I2C write
    (read it with :meth:`ServerProcess.state`); ``stderr``: where the server's log lines go;
    ``key``: the rig key (default: a fresh random one), handed over on the server's stdin;
    ``authenticate=False``: no key at all (the server then listens on loopback only); ``tls``:
    (certificate, private key) PEM files."""
    if authenticate and key is None:
        key = auth.new_key()
    if not authenticate:
        key = None
    cmd = server_command(sample_name, host=host, watchdog_ms=watchdog_ms, emulate=emulate,
                         calibration=calibration, limits=limits, key_from_stdin=key is not None,
                         tls=tls) + list(extra_args)
    if state_file is not None:
        cmd += ["--state-file", str(state_file)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE if key is not None else subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=stderr, text=True, env=env)
    assert proc.stdout is not None
    if proc.stdin is not None:
        try:
            proc.stdin.write((key.hex() if key is not None else "") + "\n")
            proc.stdin.close()
        except BrokenPipeError:  # the server exited at once: reported below with its exit code
            pass
    deadline = time.monotonic() + ready_timeout_s
    line = ""
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                break
            line = proc.stdout.readline()
            if not line:
                break
            m = _LISTENING.search(line)
            if m:
                return ServerProcess(proc, m.group(1), int(m.group(2)),
                                     None if state_file is None else Path(state_file), key)
    code = proc.poll()
    if code is None:
        proc.kill()
        proc.wait()
    raise DeviceError(
        f"rig server did not start within {ready_timeout_s:.0f} s (exit code {proc.returncode}, "
        f"last output {line.strip()!r}); command: {' '.join(cmd)}"
    )
