"""Reading a run's recording back (rerun-sdk 0.41 ``rerun.chunk.RrdReader``), e.g. to check a run.

``read_rrd(path)`` returns every logged row of the recording store as :class:`Row` values
(entity path, ``evaluation`` index or None for static/untimed rows, every index by name, and the data components as
Python values, e.g. ``"Scalars:scalars"``, ``"TextLog:text"``, ``"Points3D:positions"``,
``"EncodedImage:media_type"``). ``has_blueprint(path)`` says whether a blueprint is embedded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from metatwin.core.errors import ConfigError


@dataclass(frozen=True)
class Row:
    entity: str
    evaluation: int | None
    static: bool
    data: dict[str, Any]
    #: every index (timeline) of the row by name, as an integer: a sequence number, or ns for a
    #: time (e.g. ``time`` of a ``metatwin response`` recording, ``log_time``)
    times: dict[str, Any] = field(default_factory=dict)


def _reader(path: str | Path) -> Any:
    try:
        from rerun.chunk import RrdReader
    except ImportError as exc:  # pragma: no cover - rerun-sdk is a dependency
        raise ConfigError(f"reading {path} needs rerun-sdk >= 0.41 ({exc})") from None
    if not Path(path).is_file():
        raise ConfigError(f"{path}: no such recording")
    try:
        return RrdReader(str(path))
    except Exception as exc:  # the reader raises plain exceptions for damaged files
        raise ConfigError(f"{path}: not a readable rerun recording ({exc})") from None


def read_rrd(path: str | Path) -> list[Row]:
    """Every row of the first recording store in ``path``, in chunk order."""
    import pyarrow as pa  # (rerun-sdk's own dependency: its chunks are Arrow record batches)

    rows: list[Row] = []
    for chunk in _reader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        data_cols = [f.name for f in batch.schema
                     if f.metadata and f.metadata.get(b"rerun:kind") == b"data"]
        index_cols = {f.name: batch.column(f.name).cast(pa.int64()).to_pylist() for f in batch.schema
                      if f.metadata and f.metadata.get(b"rerun:kind") == b"index"}
        index = index_cols.get("evaluation")
        columns = {name: batch.column(name).to_pylist() for name in data_cols}
        for i in range(batch.num_rows):
            values = {name: col[i] for name, col in columns.items() if col[i] is not None}
            times = {name: col[i] for name, col in index_cols.items() if col[i] is not None}
            rows.append(Row(chunk.entity_path, None if index is None else index[i], chunk.is_static, values, times))
    return rows


def has_blueprint(path: str | Path) -> bool:
    """Whether ``path`` embeds a blueprint store (the default layout of the viewer)."""
    return bool(_reader(path).blueprints())
