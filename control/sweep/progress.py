"""The sweep's progress on stderr: one carriage-return bar (cases done / total, failures, running,
elapsed, ETA) on a terminal, and a line per finished case (on a terminal above the bar; elsewhere,
e.g. a log file, the lines alone)."""

from __future__ import annotations

import time
from typing import TextIO

__all__ = ["ProgressBar", "clock"]


def clock(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss``) of ``seconds``."""
    s = max(0, int(seconds + 0.5))
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class ProgressBar:
    """``total`` cases of which ``skipped`` were found finished; call :meth:`case` per finished case."""

    def __init__(self, stream: TextIO | None, name: str, total: int, skipped: int = 0, width: int = 24) -> None:
        self.stream = stream
        self.name = name
        self.total = total
        self.skipped = skipped
        self.done = skipped
        self.failed = 0
        self.ran = 0
        self.running = 0
        self.width = width
        self.t0 = time.monotonic()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def eta_s(self) -> float | None:
        """Seconds left at the rate of the cases run so far (None before the first)."""
        if self.ran == 0:
            return None
        rate = (time.monotonic() - self.t0) / self.ran
        return rate * (self.total - self.done)

    def line(self) -> str:
        frac = self.done / self.total if self.total else 1.0
        filled = int(frac * self.width + 0.5)
        eta = self.eta_s()
        return (f"sweep {self.name} [{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} done, "
                f"{self.failed} failed, {self.running} running, {clock(time.monotonic() - self.t0)} elapsed, "
                f"ETA {clock(eta) if eta is not None else '?'}")

    def _write(self, text: str) -> None:
        if self.stream is None:
            return
        self.stream.write(text)
        self.stream.flush()

    def show(self) -> None:
        if self.tty:
            self._write("\r\033[K" + self.line())

    def case(self, message: str, failed: bool) -> None:
        self.done += 1
        self.ran += 1
        self.failed += int(failed)
        if self.tty:
            self._write("\r\033[K" + message + "\n")
            self.show()
        else:
            self._write(f"{message} [{self.line()}]\n")

    def close(self) -> None:
        if self.tty:
            self._write("\r\033[K" + self.line() + "\n")
