"""The sweep folder without a twin: rows written one file each and atomically, read back by
pyarrow as one table; case folders replaced whole; the progress line; the plots and the recording
from synthetic rows."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from metatwin.control.rrd import has_blueprint, read_rrd
from metatwin.control.sweep.cases import build_cases
from metatwin.control.sweep.plots import write_plots
from metatwin.control.sweep.progress import ProgressBar, clock
from metatwin.control.sweep.record import write_recording
from metatwin.control.sweep.spec import load_sweep
from metatwin.control.sweep.store import Store, row_schema

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "scenarios" / "2x2_nonlinear.toml"


def sweep(tmp_path: Path, axes: str, extra: str = "") -> tuple:
    f = tmp_path / "s.toml"
    f.write_text(f'[sweep]\nscenario = "{BASE}"\ncontrollers = ["model", "broyden"]\n{extra}{axes}')
    spec = load_sweep(f)
    return spec, build_cases(spec, tmp_path / "out")


def fake_rows(cases, fail: set[str] = frozenset()) -> dict[str, dict]:
    rows = {}
    for c in cases:
        x = sum(float(v) for v in c.params.values() if isinstance(v, int | float))
        done = c.id not in fail
        rows[c.id] = {"id": c.id, "index": c.index, "status": "done" if done else "failed",
                      "error": None if done else "ConfigError: bad", "fingerprint": c.fingerprint,
                      "metrics.model.max_abs_error": 0.01 * (1 + x) if done else None,
                      "metrics.broyden.max_abs_error": 0.002 * (1 + x) if done else None,
                      "metrics.model.evaluations": 1 if done else None}
    return rows


def test_rows_are_one_file_each_and_read_back_as_one_table(tmp_path):
    spec, cases = sweep(tmp_path, '[[axis]]\nkey = "perturbation.cut"\nvalues = [[], ["row0.1"]]\n'
                                  '[[axis]]\nkey = "field.tesla"\nvalues = [0.2, 0.24]\n')
    store = Store(tmp_path / "out")
    schema = row_schema({k: [c.params[k] for c in cases] for k in cases[0].params}, ("model", "broyden"),
                        spec.metrics)
    rows = fake_rows(cases, fail={"c0002"})
    for r in rows.values():
        r["params.perturbation.cut"] = json.dumps(cases[r["index"]].params["perturbation.cut"])
        r["params.field.tesla"] = cases[r["index"]].params["field.tesla"]
        store.write_row(r, schema)
    # a row written twice is one row; a temporary file left by a kill -9 is not read
    store.write_row(rows["c0001"], schema)
    (store.results / ".c0003.parquet.tmp-999").write_bytes(b"PAR1 half a file")
    table = pq.read_table(store.results)
    assert table.num_rows == 4 and sorted(table.column("id").to_pylist()) == [c.id for c in cases]
    assert table.schema.field("params.field.tesla").type == "double"
    back = store.rows()
    assert back["c0002"]["status"] == "failed" and back["c0002"]["metrics.model.max_abs_error"] is None
    assert back["c0000"]["metrics.model.evaluations"] == 1
    assert store.clean() == [store.results / ".c0003.parquet.tmp-999"]
    # a damaged part (not possible through write_row, but a disk can lie) counts as missing
    store.part("c0003").write_bytes(b"not parquet")
    assert set(store.rows()) == {"c0000", "c0001", "c0002"}


def test_a_case_folder_is_replaced_whole(tmp_path):
    store = Store(tmp_path)
    store.write_case("c0000", {"summary.json": b"{}", "run.rrd": b"1"})
    store.write_case("c0000", {"summary.json": b'{"again": 1}'})
    assert sorted(p.name for p in (store.cases / "c0000").iterdir()) == ["summary.json"]
    assert not [p for p in store.cases.iterdir() if p.name.startswith(".")]


def test_progress_line_counts_and_eta():
    buf = io.StringIO()
    bar = ProgressBar(buf, "demo", total=4, skipped=1)
    assert "1/4 done" in bar.line() and "ETA ?" in bar.line()
    bar.case("case c0001 done", failed=False)
    bar.case("case c0002 failed", failed=True)
    text = buf.getvalue()
    assert "3/4 done, 1 failed" in text and "case c0002 failed" in text and "ETA" in text
    assert clock(3725) == "1:02:05" and clock(65) == "1:05"


def _png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 300
    return img


def test_a_2d_grid_gets_heatmaps_and_a_1d_axis_lines(tmp_path):
    spec, cases = sweep(tmp_path, '[[axis]]\nkey = "field.dx_mm"\nvalues = [0.0, 4.0, 8.0]\n'
                                  '[[axis]]\nkey = "field.dy_mm"\nvalues = [0.0, 6.0]\n')
    rows = fake_rows(cases, fail={"c0004"})
    (p,) = write_plots(tmp_path / "plots", spec, cases, rows, ("model", "broyden"))
    assert p.name == "max_abs_error_heatmap.png"
    img = _png(p)
    assert img.std() > 20  # a picture, not a blank canvas
    spec1, cases1 = sweep(tmp_path, '[[axis]]\nkey = "field.dx_mm"\nvalues = [0.0, 4.0, 8.0]\n')
    (q,) = write_plots(tmp_path / "plots1", spec1, cases1, fake_rows(cases1), ("model", "broyden"))
    assert q.name == "max_abs_error_lines.png"
    _png(q)


def test_drawn_axes_get_scatter_and_spread(tmp_path):
    spec, cases = sweep(tmp_path, '[[axis]]\nkey = "pi.young_gpa"\nlow = 2.25\nhigh = 2.75\n',
                        'samples = 6\n')
    paths = write_plots(tmp_path / "plots", spec, cases, fake_rows(cases), ("model", "broyden"))
    assert [p.name for p in paths] == ["max_abs_error_scatter.png", "max_abs_error_spread.png"]
    for p in paths:
        _png(p)


def test_the_recording_holds_metrics_against_the_swept_values(tmp_path):
    spec, cases = sweep(tmp_path, '[[axis]]\nkey = "field.dx_mm"\nvalues = [0.0, 4.0]\n'
                                  '[[axis]]\nkey = "field.dy_mm"\nvalues = [0.0, 6.0]\n')
    rows = fake_rows(cases, fail={"c0003"})
    plots = write_plots(tmp_path / "plots", spec, cases, rows, ("model", "broyden"))
    rrd = write_recording(tmp_path / "sweep.rrd", spec, cases, rows, ("model", "broyden"), plots)
    got = read_rrd(rrd)
    assert has_blueprint(rrd)
    by = {}
    for r in got:
        by.setdefault(r.entity, []).append(r)
    scal = {r.times["case"]: r.data["Scalars:scalars"][0] for r in by["/metrics/model/max_abs_error"]}
    assert scal == pytest.approx({0: 0.01, 1: 0.07, 2: 0.05})  # the failed case logs no metric
    (pts,) = by["/map/broyden"]
    xyz = np.asarray(pts.data["Points3D:positions"])
    assert xyz.shape == (3, 3)
    assert np.allclose(sorted(map(tuple, xyz)), sorted([(0, 0, 0.2), (0, 6, 1.4), (4, 0, 1.0)]))
    assert any("failed" in r.data["TextLog:text"][0] for r in by["/events"])
    assert "/plots/max_abs_error_heatmap" in by
