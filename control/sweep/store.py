"""The sweep folder on disk: every finished case written at once, atomically, so nothing is lost.

Layout of ``DIR``::

    sweep.json              the sweep: file text, version, commit, every case's id, params, seed
                            and fingerprint (written before the first case runs)
    nominal/coupling.json   the nominal model C (sweep.model = "nominal")
    results.parquet/        a Parquet dataset: one file per finished case, <id>.parquet (one row)
    cases/<id>/             the case's run folder (scenario.json, summary.json, coupling.json, run.rrd)
    summary.json, plots/, sweep.rrd   written at the end

A row is written to a hidden temporary file in ``results.parquet/``, flushed to disk and renamed
into place (``os.replace``, atomic on POSIX), after the case's folder is in place; a reader
(``pyarrow.parquet.read_table(DIR / "results.parquet")``, pandas, DuckDB) skips hidden files. A
``kill -9`` at any instant leaves every earlier row whole and at most a hidden temporary file or a
case folder without a row, which ``--resume`` runs again. One row per case id, by construction:
re-running a case replaces its file.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from metatwin.core.errors import ConfigError

__all__ = ["Store", "row_schema"]

INT_METRICS = ("evaluations", "iterations")


def _param_type(values: Iterable[Any]) -> pa.DataType:
    vals = list(values)
    if vals and all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if vals and all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    if vals and all(isinstance(v, str) for v in vals):
        return pa.string()
    return pa.string()  # lists, tables, mixtures: their JSON text


def param_value(value: Any, kind: pa.DataType) -> Any:
    """A swept value as its column stores it."""
    if kind == pa.string() and not isinstance(value, str):
        return json.dumps(value)
    if kind == pa.float64():
        return float(value)
    return value


def row_schema(params: dict[str, list[Any]], controllers: Iterable[str], metrics: Iterable[str]) -> pa.Schema:
    """The one schema of every row: bookkeeping, ``params.<key>`` (typed from the axis's values) and
    ``metrics.<controller>.<metric>`` (float, or integer for counts; null for a failed case)."""
    fields = [
        pa.field("id", pa.string()), pa.field("index", pa.int64()), pa.field("status", pa.string()),
        pa.field("error", pa.string()), pa.field("failure", pa.string()), pa.field("attempts", pa.int64()),
        pa.field("seed", pa.int64()), pa.field("fingerprint", pa.string()),
    ]
    fields += [pa.field(f"params.{k}", _param_type(v)) for k, v in params.items()]
    metric_list = list(metrics)
    for c in controllers:
        fields += [pa.field(f"metrics.{c}.{m}", pa.int64() if m in INT_METRICS else pa.float64())
                   for m in metric_list]
    fields += [
        pa.field("wall_s", pa.float64()), pa.field("finished_utc", pa.string()), pa.field("engine", pa.string()),
        pa.field("host", pa.string()), pa.field("pid", pa.int64()), pa.field("metatwin_version", pa.string()),
        pa.field("worker_version", pa.string()), pa.field("git_commit", pa.string()),
        pa.field("scenario", pa.string()),
    ]
    return pa.schema(fields)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Store:
    """``DIR`` of one sweep (see the module doc)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.results = self.root / "results.parquet"
        self.cases = self.root / "cases"
        self.manifest = self.root / "sweep.json"
        self.nominal = self.root / "nominal" / "coupling.json"

    # ----- the manifest --------------------------------------------------------------------------
    def read_manifest(self) -> dict[str, Any] | None:
        if not self.manifest.is_file():
            return None
        try:
            return dict(json.loads(self.manifest.read_text()))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{self.manifest}: not a sweep manifest ({exc})") from None

    def write_json(self, path: Path, data: Any) -> None:
        """``data`` as JSON at ``path``, atomically (temporary file, fsync, rename)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)

    # ----- rows ----------------------------------------------------------------------------------
    def part(self, case_id: str) -> Path:
        return self.results / f"{case_id}.parquet"

    def write_row(self, row: dict[str, Any], schema: pa.Schema) -> Path:
        """One case's row as its own Parquet file, atomically; returns its path."""
        self.results.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_pylist([{f.name: row.get(f.name) for f in schema}], schema=schema)
        dest = self.part(str(row["id"]))
        tmp = self.results / f".{dest.name}.tmp-{os.getpid()}"
        with open(tmp, "wb") as fh:
            pq.write_table(table, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, dest)
        _fsync_dir(self.results)
        return dest

    def rows(self) -> dict[str, dict[str, Any]]:
        """Every stored row by case id (a part that cannot be read counts as missing)."""
        out: dict[str, dict[str, Any]] = {}
        if not self.results.is_dir():
            return out
        for f in sorted(self.results.glob("*.parquet")):
            if f.name.startswith((".", "_")):
                continue
            try:
                rows = pq.read_table(f).to_pylist()
            except (OSError, pa.ArrowException):
                continue
            for r in rows:
                out[str(r["id"])] = r
        return out

    def table(self) -> pa.Table:
        """Every row as one table, read as any reader does (the dataset folder)."""
        return pq.read_table(self.results)

    def clean(self) -> list[Path]:
        """Remove what an interrupted session left half-written (hidden temporary files and
        folders); returns what was removed. Call only while no other driver writes here."""
        gone = []
        for folder in (self.results, self.cases, self.root):
            if not folder.is_dir():
                continue
            for p in folder.glob(".*"):
                if ".tmp-" in p.name or ".old-" in p.name:
                    if p.is_dir():
                        shutil.rmtree(p, ignore_errors=True)
                    else:
                        p.unlink(missing_ok=True)
                    gone.append(p)
        return gone

    # ----- case folders --------------------------------------------------------------------------
    def write_case(self, case_id: str, files: dict[str, bytes]) -> Path:
        """The case's run folder ``cases/<id>/`` from ``files``, replacing any earlier attempt's."""
        self.cases.mkdir(parents=True, exist_ok=True)
        dest = self.cases / case_id
        tmp = self.cases / f".{case_id}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for name, data in files.items():
            if "/" in name or name.startswith("."):
                continue
            with open(tmp / name, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        if dest.exists():
            old = self.cases / f".{case_id}.old-{os.getpid()}"
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dest)
        _fsync_dir(self.cases)
        return dest
