"""Hardware-in-the-loop on the twin, and a scenario run against an emulated rig server.

The direct twin run (in this process) identifies the model once; ``metatwin run --backend hil``
and ``--backend rig`` (separate processes, as a user runs them) load it, so every run drives the
same commands. Measurement is the twin's ground truth for the twin/HIL comparison (noise-free) and
the stereo pipeline on replayed twin images for the rig run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from metatwin.core.backend import Limits
from metatwin.core.errors import DeviceError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig.auth import load_key, new_key, write_key
from metatwin.rig.client import ClientOptions, RigClient
from metatwin.rig.hil import open_hil
from metatwin.rig.plants import RecordingPlant
from metatwin.rig.spawn import start_server

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "4x4_baseline.toml"
STEP_V = 6.0 / 4096  # one count of the shipped calibration
SETS = ["measurement.source=truth", 'controllers=["model","broyden"]', "broyden.max_evaluations=3",
        "model.n_probes=20"]
MATRIX = build_network(get_sample("4x4")).current_matrix
SAFE = [4096] * 16


def metatwin(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-c", "import sys; from metatwin.control.cli import main; sys.exit(main())", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def sets(*extra: str) -> list[str]:
    return [a for s in (*SETS, *extra) for a in ("--set", s)]


@pytest.fixture(scope="module")
def twin():
    """One twin of the (unperturbed) scenario: the direct plant, the reference, the flat scene."""
    from metatwin.control.plants import open_twin_for
    from metatwin.control.scenario import load_scenario
    from metatwin.core.overrides import parse_assignments

    with open_twin_for(load_scenario(SCENARIO, parse_assignments(SETS)), perturbed=False) as t:
        yield t


@pytest.fixture(scope="module")
def direct(tmp_path_factory, twin):
    """The direct twin loop; its identified model and a flat stereo pair."""
    from metatwin.control.plants import calibration_for
    from metatwin.control.run import run_scenario
    from metatwin.control.scenario import load_scenario
    from metatwin.core.overrides import parse_assignments

    folder = tmp_path_factory.mktemp("direct")
    scn = load_scenario(SCENARIO, parse_assignments(SETS))
    assert not scn.perturbation.cut and scn.perturbation.mass_mg == 0  # plant == reference: one twin serves both
    out = run_scenario(scn, backend="twin", out_dir=folder / "run", progress=None, plant=twin, reference=twin)
    twin.reset()  # the rig's "cameras": the flat scene, replayed
    frame = twin.capture()
    replay = folder / "replay"
    replay.mkdir()
    cv2.imwrite(str(replay / "left.png"), cv2.cvtColor(frame.left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(replay / "right.png"), cv2.cvtColor(frame.right, cv2.COLOR_RGB2BGR))
    cal = calibration_for(scn, "twin", folder)
    return {"summary": out.summary, "model": out.folder / "coupling.json", "replay": replay, "calibration": cal,
            "folder": folder}


def rows(summary: dict) -> dict[str, dict]:
    return {r["controller"]: r for r in summary["controllers"]}


def test_hil_reaches_the_same_result_as_the_direct_twin_loop(direct, twin):
    """``--backend hil`` as ``metatwin run`` opens it (metatwin.control.plants -> metatwin.rig.hil: a server process,
    the client, the emulated chips), on a fresh twin plant; the model comes from the direct run."""
    from metatwin.control.run import run_scenario
    from metatwin.control.scenario import load_scenario
    from metatwin.core.overrides import parse_assignments

    scn = load_scenario(SCENARIO, parse_assignments([*SETS, f"model.file={direct['model']}"]))
    hil = run_scenario(scn, backend="hil", out_dir=direct["folder"] / "hil", progress=None, reference=twin).summary
    assert hil["backend"] == "hil" and (direct["folder"] / "hil" / "run.rrd").is_file()
    ref, hil_rows = rows(direct["summary"]), rows(hil)
    assert set(hil_rows) == {"model", "broyden"}
    for name, tol_counts in (("model", 1.0), ("broyden", 2.0)):
        v_twin, v_hil = np.array(ref[name]["volts"]), np.array(hil_rows[name]["volts"])
        counts = v_hil / STEP_V
        assert np.allclose(counts, np.round(counts), atol=1e-9), "HIL volts must come from 12-bit duties"
        assert not np.allclose(v_twin / STEP_V, np.round(v_twin / STEP_V), atol=1e-6)  # the twin's are not
        assert np.max(np.abs(v_hil - v_twin)) <= tol_counts * STEP_V + 1e-12, name
        assert np.all(v_hil <= 4.0) and np.max(np.abs(MATRIX @ v_hil)) <= 27.5 * (1 + 1e-9)
        assert hil_rows[name]["evaluations"] == ref[name]["evaluations"]
        assert abs(hil_rows[name]["max_abs_error"] - ref[name]["max_abs_error"]) < 2e-4, name
        assert abs(hil_rows[name]["rms_error"] - ref[name]["rms_error"]) < 2e-4, name
    assert ref["broyden"]["max_abs_error"] < ref["model"]["max_abs_error"]  # the loop did improve


def test_a_scenario_runs_against_an_emulated_rig_server(direct, tmp_path):
    """``metatwin run --backend rig --rig HOST:PORT`` with replayed cameras; the chips held the
    model-driven command while the frame was taken."""
    seen: list[list[int]] = []
    stop = threading.Event()
    log = tmp_path / "server.log"
    key_file = write_key(tmp_path / "rig.key", new_key())
    with log.open("w") as err, start_server("4x4", watchdog_ms=5000, state_file=tmp_path / "state.json",
                                            stderr=err, key=load_key(key_file)) as srv:
        def watch() -> None:
            while not stop.is_set():
                out = srv.state()["outputs"]
                if not seen or seen[-1] != out:
                    seen.append(out)
                time.sleep(0.005)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            res = metatwin("run", str(SCENARIO), "--backend", "rig", "--rig", srv.address, "--rig-key", str(key_file),
                           *sets(f"model.file={direct['model']}", 'controllers=["model"]',
                                 "measurement.source=vision", "model.source=vision",
                                 f"measurement.calibration={direct['calibration']}", f"hil.cameras={direct['replay']}"),
                           "--out", str(tmp_path / "run"), "--json", "--quiet")
        finally:
            stop.set()
            watcher.join(2)
        assert res.returncode == 0, res.stderr[-2000:]
        summary = json.loads(res.stdout)
        with RigClient(srv.host, srv.port, MATRIX, Limits(), role="monitor", key=srv.key) as mon:
            status = mon.status()
        final = srv.state()["outputs"]
    row = rows(summary)["model"]
    assert summary["backend"] == "rig"
    volts = np.array(row["volts"])
    assert np.allclose(volts / STEP_V, np.round(volts / STEP_V), atol=1e-9)
    counts = [round(4096 - v / STEP_V) for v in volts]  # the inverting stage: 0 V <-> full on
    assert counts in seen, "the model-driven duties never reached the emulated chip"
    direct_model = np.array(rows(direct["summary"])["model"]["volts"])
    assert np.max(np.abs(volts - direct_model)) <= STEP_V  # same command as on the twin, quantised
    # the replayed scene is flat: the stereo pipeline measures ~0 and the error is the dome's peak
    peak = summary["target"]["peak_mm"] / get_sample("4x4").length_mm
    assert row["max_abs_error"] == pytest.approx(peak, abs=0.004) and not row["invalid_nodes"]
    assert final == SAFE and status["safe"] and not status["controller"] and status["watchdog_trips"] == 0
    assert seen[0] == SAFE and seen[-1] == SAFE
    assert "controller" in log.read_text() and "disconnected" in log.read_text()


# ----- the HIL backend itself, on a trivial plant ---------------------------------------------
def test_hil_backend_routes_commands_through_the_emulated_chip_and_resends_after_a_trip():
    plant = RecordingPlant(16, MATRIX)
    with open_hil(plant, "4x4", watchdog_ms=200, close_plant=True) as hil:
        assert hil.server is not None and hil.server.alive()
        assert plant.history and np.all(plant.history[-1] == 0.0)  # the safe state reached the plant first
        applied = hil.apply(np.full(16, 1.0))
        assert np.allclose(applied, plant.volts) and np.allclose(applied, 1.0, atol=STEP_V / 2)
        assert np.allclose(applied / STEP_V, np.round(applied / STEP_V))
        time.sleep(0.35)  # the watchdog trips: the emulated outputs went safe
        frame = hil.capture()
        assert hil.resends == 1 and np.allclose(frame.volts, applied)
        assert len(plant.history) == 3 and np.all(plant.history[-1] == applied)
        with pytest.raises(DeviceError, match="only the controller"):  # a monitor cannot take over
            RigClient(hil.server.host, hil.server.port, MATRIX, Limits(), role="monitor", key=hil.server.key)._request(
                {"type": "set", "seq": 100, "volts": [0.0] * 16})
        # the HIL server has a fresh key of its own: without it, nothing gets in
        assert hil.server.key is not None and len(hil.server.key) == 32 and hil.client.welcome["proof"]
        before = len(plant.history)
        for key, msg in ((None, "requires the rig key"), (bytes(32), "authentication failed")):
            with pytest.raises(DeviceError, match=msg):
                RigClient(hil.server.host, hil.server.port, MATRIX, Limits(), role="monitor", key=key)
        assert len(plant.history) == before  # the refused connections reached nothing
        server = hil.server
    assert plant.closed and not server.alive() and server.proc.returncode == 0
    assert np.all(plant.history[-1] == 0.0)


def test_rig_backend_resends_after_a_watchdog_trip(direct, tmp_path):
    from metatwin.rig.backend import open_rig

    key_file = write_key(tmp_path / "rig.key", new_key())
    with start_server("4x4", watchdog_ms=200, state_file=tmp_path / "s.json", stderr=subprocess.DEVNULL,
                      key=load_key(key_file)) as srv:
        rig = open_rig(srv.address, "4x4", str(direct["replay"]), settle_s=0.0,
                       options=ClientOptions(timeout_s=2.0), rig_key=str(key_file))
        with rig:
            applied = rig.apply(np.full(16, 0.7))
            time.sleep(0.35)
            assert srv.state()["outputs"] == SAFE
            frame = rig.capture()
            assert rig.resends == 1 and np.all(frame.volts == applied)
            assert srv.state()["outputs"] == list(rig.client.last_ack.counts) != SAFE
            assert frame.left.shape[2] == 3 and frame.truth_dz_mm is None
        assert srv.state()["outputs"] == SAFE
