"""``metatwin sweep`` on the twin: the smoke sweep on local worker processes, resumed, and a case
on a local two-CPU Ray with the same numbers; slow: the whole smoke sweep on Ray, ``kill -9`` of
the driver then ``--resume``, a worker killed mid-case (both engines), a case with a bad value."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from metatwin.control.cli.main import main
from metatwin.control.sweep.runner import case_entries, run_sweep
from metatwin.control.sweep.spec import load_sweep

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "scenarios" / "sweeps" / "smoke.toml"
METRICS = {"max_abs_error", "rms_error", "evaluations", "wall_s"}
NUMBERS = ("max_abs_error", "rms_error", "evaluations")  # wall_s is a time, not a result


def sweep_json(*args: str) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["sweep", *map(str, args), "--json", "--quiet"]) == 0
    return json.loads(out.getvalue())


def numbers(entry: dict) -> dict:
    return {c: {m: v[m] for m in NUMBERS} for c, v in entry["metrics"].items()}


def parts(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in (folder / "results.parquet").glob("c*.parquet")}


@pytest.fixture(scope="module")
def smoke_local(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "local"
    t0 = time.perf_counter()
    res = sweep_json(SMOKE, "--out", out, "--workers", "2")
    return out, res, time.perf_counter() - t0


@pytest.fixture
def no_ray_left():
    yield
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()


def test_smoke_sweep_on_local_workers_writes_every_case(smoke_local):
    out, res, _ = smoke_local
    assert (res["ran"], res["skipped"], res["failed"]) == (4, 0, 0)
    assert [c["id"] for c in res["cases"]] == ["c0000", "c0001", "c0002", "c0003"]
    for c in res["cases"]:
        assert c["status"] == "done" and c["error"] is None
        assert set(c["metrics"]) == {"model", "broyden"}
        for m in c["metrics"].values():
            assert set(m) == METRICS and 0 < m["max_abs_error"] < 0.5 and 0 < m["rms_error"] <= m["max_abs_error"]
        assert c["metrics"]["model"]["evaluations"] == 1 and c["metrics"]["broyden"]["evaluations"] <= 2
        # the row is the case's own run folder's numbers
        folder = out / "cases" / c["id"]
        summary = json.loads((folder / "summary.json").read_text())
        for row in summary["controllers"]:
            assert row["max_abs_error"] == c["metrics"][row["controller"]]["max_abs_error"]
        assert {"scenario.json", "coupling.json", "run.rrd"} <= {p.name for p in folder.iterdir()}
        scn = json.loads((folder / "scenario.json").read_text())
        assert scn["field"]["tesla"] == c["params"]["field.tesla"]
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == 4 and sorted(table.column("id").to_pylist()) == [c["id"] for c in res["cases"]]
    row = table.to_pylist()[0]
    assert row["metatwin_version"] and row["engine"] == "local" and json.loads(row["scenario"])["sample"]
    assert row["git_commit"] is None or len(row["git_commit"]) >= 40
    assert (out / "plots" / "max_abs_error_heatmap.png").is_file() and (out / "sweep.rrd").is_file()
    # the physics moved: a stronger field bends more, so the same nominal C misses differently
    errs = {tuple(c["params"].values()): c["metrics"]["model"]["max_abs_error"] for c in res["cases"]}
    assert errs[(0.208, 0.0)] != errs[(0.24, 0.0)]


def test_resume_of_a_finished_sweep_runs_nothing_and_keeps_every_row(smoke_local, tmp_path):
    out, res, _ = smoke_local
    before = parts(out)
    again = sweep_json(SMOKE, "--out", out, "--resume")
    assert (again["ran"], again["skipped"], again["failed"]) == (0, 4, 0)
    assert [numbers(c) for c in again["cases"]] == [numbers(c) for c in res["cases"]]
    assert parts(out) == before


def test_one_case_on_a_local_ray_gives_the_local_numbers(smoke_local, tmp_path, no_ray_left):
    pytest.importorskip("ray")
    out, res, _ = smoke_local
    copy = tmp_path / "ray"
    shutil.copytree(out, copy)
    (copy / "results.parquet" / "c0002.parquet").unlink()
    shutil.rmtree(copy / "cases" / "c0002")
    result = run_sweep(load_sweep(SMOKE), copy, engine="ray", workers=2, resume=True, progress=None)  # 2 CPUs
    assert (result.ran, result.skipped, result.failed) == (1, 3, 0)
    assert result.rows["c0002"]["engine"] == "ray"
    entries = {c["id"]: c for c in case_entries(result)}
    local = {c["id"]: c for c in res["cases"]}
    assert numbers(entries["c0002"]) == numbers(local["c0002"])  # bit for bit
    assert (copy / "cases" / "c0002" / "summary.json").is_file()


# ----- slow ------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_the_whole_smoke_sweep_on_ray_gives_the_local_numbers(smoke_local, tmp_path, no_ray_left):
    pytest.importorskip("ray")
    _, res, _ = smoke_local
    ray = sweep_json(SMOKE, "--engine", "ray", "--workers", "2", "--out", tmp_path / "ray")
    assert (ray["ran"], ray["failed"]) == (4, 0)
    assert [numbers(c) for c in ray["cases"]] == [numbers(c) for c in res["cases"]]


@pytest.mark.slow
def test_kill_9_of_the_driver_then_resume_loses_and_repeats_nothing(smoke_local, tmp_path):
    psutil = pytest.importorskip("psutil")
    _, res, _ = smoke_local
    out = tmp_path / "killed"
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    env = {**os.environ, "MUJOCO_GL": "egl", "TMPDIR": str(scratch)}
    proc = subprocess.Popen([sys.executable, "-m", "metatwin.control.cli", "sweep", str(SMOKE), "--out", str(out),
                             "--workers", "1", "--quiet"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 400
        while len(parts(out)) < 2:
            assert proc.poll() is None, "the sweep ended before it was killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # the orphaned worker notices and exits: nothing keeps running a case nobody will write
    _, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, alive
    assert not list(scratch.glob("metatwin-case-*"))  # and removes its case's scratch folder
    before = parts(out)
    assert len(before) >= 2
    again = sweep_json(SMOKE, "--out", out, "--resume")
    assert again["skipped"] == len(before) and again["ran"] == 4 - len(before) and again["failed"] == 0
    table = pq.read_table(out / "results.parquet")
    ids = table.column("id").to_pylist()
    assert sorted(ids) == ["c0000", "c0001", "c0002", "c0003"]  # four rows, no duplicates
    after = parts(out)
    assert all(after[name] == data for name, data in before.items())  # the finished ones not re-run
    assert [numbers(c) for c in again["cases"]] == [numbers(c) for c in res["cases"]]


def _kill_first_attempt(tmp: Path, case_id: str, killed: dict, stop: threading.Event) -> threading.Thread:
    """Kill the worker process of ``case_id``'s first attempt as soon as it starts the case (its
    scratch folder names the pid: ``metatwin-case-<id>-<pid>-*``)."""

    def watch() -> None:
        while not stop.is_set():
            for d in tmp.glob(f"metatwin-case-{case_id}-*"):
                pid = int(d.name.split("-")[3])
                time.sleep(0.3)  # mid-case: the twin is being built
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
                return
            time.sleep(0.01)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["local", "ray"])
def test_a_case_whose_worker_is_killed_is_retried_and_finishes(engine, smoke_local, tmp_path, monkeypatch,
                                                               no_ray_left):
    if engine == "ray":
        pytest.importorskip("ray")
    _, res, _ = smoke_local
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setenv("TMPDIR", str(scratch))  # the workers' scratch folders, to find the pid
    killed: dict = {}
    stop = threading.Event()
    watcher = _kill_first_attempt(scratch, "c0001", killed, stop)
    try:
        result = run_sweep(load_sweep(SMOKE), tmp_path / "out", engine=engine, workers=2, progress=None)
    finally:
        stop.set()
        watcher.join(timeout=5)
    assert "pid" in killed
    assert result.failed == 0 and result.ran == 4
    row = result.rows["c0001"]
    assert row["status"] == "done" and row["pid"] != killed["pid"]
    if engine == "local":
        assert row["attempts"] == 2
    entries = {c["id"]: numbers(c) for c in case_entries(result)}
    assert entries == {c["id"]: numbers(c) for c in res["cases"]}


@pytest.mark.slow
def test_a_case_with_a_bad_value_is_one_failed_row_and_the_sweep_goes_on(tmp_path):
    """A value only the twin checks (the camera's field of view: ``[camera]`` passes through the
    scenario) fails its case, once, with its one-line error; the other case is done."""
    base = json.dumps(str(ROOT / "scenarios" / "2x2_nonlinear.toml"))
    text = SMOKE.read_text().replace('"../2x2_nonlinear.toml"', base)
    head = text.split("[[axis]]")[0]
    f = tmp_path / "bad.toml"
    f.write_text(head + '[[axis]]\nkey = "camera.fovy_deg"\nvalues = [30.0, 500.0]\n')
    out = tmp_path / "out"
    res = sweep_json(f, "--out", out, "--workers", "2")
    assert (res["ran"], res["failed"]) == (2, 1)
    good, bad = res["cases"]
    assert good["status"] == "done" and bad["status"] == "failed" and bad["metrics"] is None
    assert "camera.fovy_deg" in bad["error"] and "\n" not in bad["error"]
    table = pq.read_table(out / "results.parquet").to_pylist()
    (row,) = [r for r in table if r["id"] == bad["id"]]
    assert row["failure"] == "error" and row["attempts"] == 1
    again = sweep_json(f, "--out", out, "--resume")  # a deterministic failure is not run again
    assert (again["ran"], again["skipped"], again["failed"]) == (0, 2, 1)


@pytest.mark.slow
def test_a_sweep_joins_a_running_cluster_at_its_address(smoke_local, tmp_path, no_ray_left):
    """``ray start --head`` as a user starts a cluster, then ``--engine ray --address``; the head's
    processes are stopped by their pids (``ray stop`` would stop every Ray on the machine)."""
    pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")
    import socket
    import tempfile

    _, res, _ = smoke_local
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    temp = tempfile.mkdtemp(prefix="mtray-head-", dir="/tmp")
    ray_cli = Path(sys.executable).with_name("ray")
    env = {**os.environ, "RAY_worker_niceness": "0"}
    subprocess.run([str(ray_cli), "start", "--head", f"--port={port}", "--num-cpus=1", "--include-dashboard=false",
                    f"--temp-dir={temp}", "--disable-usage-stats"], check=True, env=env, capture_output=True,
                   timeout=300)
    try:
        copy = tmp_path / "joined"
        shutil.copytree(smoke_local[0], copy)
        (copy / "results.parquet" / "c0001.parquet").unlink()
        result = run_sweep(load_sweep(SMOKE), copy, engine="ray", address=f"127.0.0.1:{port}", resume=True,
                           progress=None)
        assert (result.ran, result.failed) == (1, 0)
        entries = {c["id"]: numbers(c) for c in case_entries(result)}
        assert entries["c0001"] == numbers(res["cases"][1])
    finally:
        procs = [p for p in psutil.process_iter(["cmdline"]) if temp in " ".join(p.info["cmdline"] or [])]
        for p in procs:
            with contextlib.suppress(psutil.Error):
                p.terminate()
        _, alive = psutil.wait_procs(procs, timeout=20)
        for p in alive:
            with contextlib.suppress(psutil.Error):
                p.kill()
        shutil.rmtree(temp, ignore_errors=True)
