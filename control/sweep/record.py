"""The sweep's rerun recording, ``DIR/sweep.rrd``: the metrics against the swept parameters.

Entity paths (timeline ``case``: the case's index)::

    metrics/<controller>/<metric>   Scalars per done case (errors as fractions of L)
    params/<key>                    Scalars of each numeric swept value per case
    map/<controller>                Points3D (static): x, y = the first two swept values (y = 0 with
                                    one axis; a listed non-numeric value by its position), z = max |e|
                                    in % of L, coloured by it; labelled with the case id
    plots/<name>                    the PNGs (EncodedImage, static)
    events                          TextLog: one line per case (its values, status, error)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["write_recording"]


def _position(values: Sequence[Any], v: Any) -> float:
    if isinstance(v, int | float) and not isinstance(v, bool):
        return float(v)
    known = [json.dumps(x, sort_keys=True) for x in values]
    key = json.dumps(v, sort_keys=True)
    return float(known.index(key)) if key in known else 0.0


def _colors(pct: np.ndarray) -> np.ndarray:
    """(n, 3) uint8: green (0) - yellow - red (>= the largest value)."""
    top = float(np.nanmax(pct)) if np.isfinite(pct).any() else 1.0
    t = np.clip(np.nan_to_num(pct) / max(top, 1e-9), 0.0, 1.0)
    return (np.column_stack([np.minimum(1.0, 2 * t), np.minimum(1.0, 2 * (1 - t)), np.zeros_like(t)]) * 255).astype(
        np.uint8)


def write_recording(path: Path, spec: Any, cases: Sequence[Any], rows: dict[str, dict[str, Any]],
                    controllers: Sequence[str], plots: Sequence[Path]) -> Path:
    """Write ``path`` (see the module doc) from every row; returns it."""
    import rerun as rr
    import rerun.blueprint as rrb

    tabs = [rrb.Spatial3DView(origin="/map", name="max |e| (% L) over the swept values"),
            rrb.TimeSeriesView(origin="/metrics", name="metrics per case"),
            rrb.TimeSeriesView(origin="/params", name="swept values per case")]
    tabs += [rrb.Spatial2DView(origin=f"/plots/{p.stem}", name=p.stem) for p in plots]
    tabs.append(rrb.TextLogView(origin="/events", name="cases"))
    rec = rr.RecordingStream("metatwin", recording_id=None)
    rec.save(path, default_blueprint=rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False))
    rec.send_recording_name(f"sweep {spec.name}")
    try:
        axes = list(spec.axes)
        for c in cases:
            row = rows.get(c.id, {})
            rec.set_time("case", sequence=c.index)
            for a in axes:
                v = c.params[a.key]
                if isinstance(v, int | float) and not isinstance(v, bool):
                    rec.log(f"params/{a.key}", rr.Scalars(float(v)))
            status = row.get("status", "missing")
            if status == "done":
                for ctl in controllers:
                    for m in spec.metrics:
                        v = row.get(f"metrics.{ctl}.{m}")
                        if v is not None:
                            rec.log(f"metrics/{ctl}/{m}", rr.Scalars(float(v)))
            params = ", ".join(f"{k} = {v!r}" for k, v in c.params.items())
            text = f"{c.id} ({params}): {status}" + (f": {row.get('error')}" if row.get("error") else "")
            rec.log("events", rr.TextLog(text, level="INFO" if status == "done" else "WARN"))
        if axes and "max_abs_error" in spec.metrics:
            xa = axes[0]
            ya = axes[1] if len(axes) > 1 else None
            for ctl in controllers:
                pts, labels, pct = [], [], []
                for c in cases:
                    row = rows.get(c.id, {})
                    v = row.get(f"metrics.{ctl}.max_abs_error") if row.get("status") == "done" else None
                    if v is None:
                        continue
                    x = _position(xa.values, c.params[xa.key])
                    y = _position(ya.values, c.params[ya.key]) if ya is not None else 0.0
                    pts.append((x, y, 100.0 * float(v)))
                    labels.append(c.id)
                    pct.append(100.0 * float(v))
                if pts:
                    rec.log(f"map/{ctl}", rr.Points3D(np.asarray(pts), colors=_colors(np.asarray(pct)), radii=0.15,
                                                      labels=labels), static=True)
        for p in plots:
            rec.log(f"plots/{p.stem}", rr.EncodedImage(contents=p.read_bytes(), media_type="image/png"), static=True)
    finally:
        rec.flush()
        rec.disconnect()
    return path
