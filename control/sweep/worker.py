"""One case of a sweep, run where a worker is: a local worker process or a Ray task on any node.

:func:`run_case` takes a :class:`CaseTask` (plain data: the case's resolved scenario as JSON and,
in the nominal mode, the nominal model's file text), runs it with
:func:`metatwin.control.run.run_scenario` in a scratch folder laid out as the sweep folder
(``cases/<id>/``, ``nominal/coupling.json``), and returns a :class:`CaseResult`: the case's numbers
and its run folder's files as bytes, for the driver to write. Nothing of the sweep folder is
touched here, so a task that dies, or runs twice, leaves nothing half-written.

An error the case raises (a :class:`~metatwin.core.errors.MetatwinError`, or any exception of the
run) is the case's result: ``status = "failed"`` with the one-line error, never an exception out
of the task, so neither engine retries a case that fails the same way every time. Only a worker
that dies (killed, out of memory, node lost) is retried.

The scratch folder's name holds the case id and the worker's pid:
``$TMPDIR/metatwin-case-<id>-<pid>-*``.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["CaseResult", "CaseTask", "current_scratch", "one_line", "run_case"]

_scratch: list[Path] = []  # the scratch folder of the case this process runs now


def current_scratch() -> Path | None:
    """The scratch folder of the case running in this process (None between cases)."""
    return _scratch[-1] if _scratch else None


@dataclass(frozen=True)
class CaseTask:
    id: str
    scenario_json: str
    metrics: tuple[str, ...]
    nominal_json: str | None = None


@dataclass
class CaseResult:
    """``status``: ``done`` or ``failed``; ``metrics``: controller -> metric -> value (None for a
    failed case); ``files``: the run folder's files by name (bytes)."""

    id: str
    status: str
    error: str | None
    metrics: dict[str, dict[str, Any]] | None
    wall_s: float
    host: str
    pid: int
    version: str
    files: dict[str, bytes] = field(default_factory=dict)


def one_line(exc: BaseException) -> str:
    """The error as one line: a metatwin error's own message, else ``Type: message``."""
    from metatwin.core.errors import MetatwinError

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return text if isinstance(exc, MetatwinError) and text else f"{type(exc).__name__}: {text}".rstrip(": ")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("metatwin")
    except Exception:
        return ""


def _metrics(summary: dict[str, Any], names: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for row in summary.get("controllers", []):
        out[str(row["controller"])] = {m: row.get(m) for m in names}
    return out


def run_case(task: CaseTask) -> CaseResult:
    """Run one case (see the module doc); never raises for an error of the case itself."""
    t0 = time.perf_counter()
    scratch = Path(tempfile.mkdtemp(prefix=f"metatwin-case-{task.id}-{os.getpid()}-"))
    _scratch.append(scratch)
    run_dir = scratch / "run"
    status, error, metrics = "failed", None, None
    try:
        case_dir = scratch / "cases" / task.id
        case_dir.mkdir(parents=True)
        if task.nominal_json is not None:
            (scratch / "nominal").mkdir()
            (scratch / "nominal" / "coupling.json").write_text(task.nominal_json)
        (case_dir / "scenario.json").write_text(task.scenario_json)
        try:
            from metatwin.control.run import run_scenario
            from metatwin.control.scenario import load_scenario

            scn = load_scenario(case_dir / "scenario.json")
            out = run_scenario(scn, backend="twin", out_dir=run_dir, progress=None)
            metrics = _metrics(out.summary, task.metrics)
            status = "done"
        except Exception as exc:  # the case's own failure: its result, not the worker's death
            error = one_line(exc)
        files = {p.name: p.read_bytes() for p in sorted(run_dir.glob("*")) if p.is_file()} if run_dir.is_dir() else {}
        files["scenario.json"] = task.scenario_json.encode()  # model.file relative to the case folder
        return CaseResult(task.id, status, error, metrics, time.perf_counter() - t0, socket.gethostname(),
                          os.getpid(), _version(), files)
    finally:
        _scratch.remove(scratch)
        shutil.rmtree(scratch, ignore_errors=True)
