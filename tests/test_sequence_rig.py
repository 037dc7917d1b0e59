"""A sequence on the rig's wall clock: the schedule streamed to an emulated rig server at the
frame rate, the watchdog armed, the safe state after a stalled stream, and each capture of a
stand-in camera scored against the target at its timestamp; and the HIL path's stream frames."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from metatwin.control.sequences.clock import WallClock
from metatwin.core.backend import Frame, Limits
from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig.backend import STALL_PERIODS, RigBackend
from metatwin.rig.cameras import StereoShot
from metatwin.rig.client import ClientOptions, RigClient
from metatwin.rig.spawn import start_server

SAMPLE = get_sample("2x2-nonlinear")
MATRIX = build_network(SAMPLE).current_matrix
FPS = 30.0
WATCHDOG_MS = 300.0


class StillCameras:
    """A stereo source that returns a small grey pair at once, stamped with the monotonic clock."""

    def __init__(self) -> None:
        self.shots = 0

    def capture(self) -> StereoShot:
        self.shots += 1
        image = np.full((8, 8, 3), 128, dtype=np.uint8)
        t = time.monotonic()
        return StereoShot(image, image.copy(), t, t)

    def close(self) -> None:
        return None


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    state = tmp_path_factory.mktemp("rig") / "state.json"
    with start_server(SAMPLE.name, watchdog_ms=WATCHDOG_MS, state_file=state, stderr=subprocess.DEVNULL) as s:
        yield s


def _rig(srv) -> RigBackend:
    client = RigClient(srv.host, srv.port, MATRIX, Limits(), options=ClientOptions(timeout_s=2.0), key=srv.key)
    return RigBackend(client, StillCameras(), settle_s=0.0)


def _status(srv) -> dict:
    with RigClient(srv.host, srv.port, MATRIX, Limits(), role="monitor", key=srv.key) as mon:
        return mon.status()


def _safe(state: dict) -> bool:
    return all(count == 4096 for count in state["outputs"])  # full on: 0 V on every port


def _wait_safe(srv, timeout_s: float) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        state = srv.state()
        if _safe(state):
            return state
        time.sleep(0.002)
    raise AssertionError(f"not safe within {timeout_s} s")


def test_a_schedule_streams_at_the_frame_rate_and_a_stalled_stream_goes_safe(srv):
    """12 frames at 30 fps: each sent at its instant (late by the scheduler's wake-up only, which
    the bounds allow up to half a period on a loaded machine), written by the server at the
    frame rate with no frame lost, each capture just before the next switch; then the stream
    stops without its end and the server goes safe STALL_PERIODS periods after the last frame."""
    rng = np.random.default_rng(0)
    volts = rng.uniform(0.0, 0.3, (12, SAMPLE.n_ports))
    before = _status(srv)
    with _rig(srv) as rig:
        clock = WallClock(rig, FPS)
        clock.start()
        for k, v in enumerate(volts):
            clock.switch_at(k / FPS, v)
            clock.capture_at((k + 1) / FPS)  # the camera thread's
        # the stream stops here without its end: the server holds the last frame STALL_PERIODS periods
        last_write = rig.stream_acks[-1][1]
        state = _wait_safe(srv, 2.0)
        after = _status(srv)
        stalled_ms = 1e3 * (state["t_s"] - last_write)  # the server's clock, on both sides
        writes = np.array([t for _, t in rig.stream_acks])
        clock.stop()
        captures = [t for _, t in clock.captures]
        assert len(captures) == 12 and all(isinstance(f, Frame) for f, _ in clock.captures)
    period = 1e3 / FPS
    sent_late = np.array(clock.switch_s) * 1e3 - np.arange(12) * period  # the client's instants, ms late
    assert np.all(sent_late > -0.5) and float(np.median(sent_late)) < 0.5 * period
    gaps = np.diff(writes) * 1e3  # the server's write instants: every frame arrives, in order, at the rate
    assert abs((writes[-1] - writes[0]) * 1e3 / (len(writes) - 1) - period) < 0.15 * period
    assert abs(float(np.median(gaps)) - period) < 0.25 * period and np.all((gaps > 0) & (gaps < STALL_PERIODS * period))
    late = np.array(captures) - np.arange(1, 13) / FPS  # each capture just before the next switch
    assert np.all(late > -1e-3) and float(np.median(late)) < 0.5 / FPS
    assert 0.9 * STALL_PERIODS * period <= stalled_ms <= STALL_PERIODS * period + 0.5 * WATCHDOG_MS
    assert after["stream_stalls"] == before["stream_stalls"] + 1 and after["safe"]
    assert after["watchdog_trips"] == before["watchdog_trips"]  # the stall came first


def test_the_watchdog_stays_armed_and_bounds_the_stream(srv):
    before = _status(srv)
    with _rig(srv) as rig:
        with pytest.raises(ConfigError, match="needs a rig watchdog of at least 400 ms"):
            rig.stream_open(100.0)  # a period above a quarter of the 300 ms watchdog: nothing is sent
        assert rig.client.last_ack.seq == 1  # only the safe state of the connection
        with pytest.raises(DeviceError, match="exceeds the watchdog"):  # the server's own bound
            rig.client.stream(np.full(SAMPLE.n_ports, 0.1), stall_ms=2 * WATCHDOG_MS)
        ack = rig.client.stream(np.array([0.3, 0, 0, 0, 0, 0, 0.1, 0]))  # no stall_ms: the watchdog alone
        assert ack.t_s is not None and not _safe(srv.state())
        state = _wait_safe(srv, 2.0)
        assert 0.8 * WATCHDOG_MS <= 1e3 * (state["t_s"] - ack.t_s) <= 1.6 * WATCHDOG_MS
    after = _status(srv)
    assert after["watchdog_trips"] == before["watchdog_trips"] + 1
    assert after["stream_stalls"] == before["stream_stalls"]


def _frames_scenario(folder: Path, compensate: bool) -> Path:
    t = [k / 30 for k in range(8)]
    rows = [[0.3 * math.sin(math.pi * k / 7) * s for s in (1.0, 0.5, 0.5, -0.5)] for k in range(8)]
    (folder / "frames.json").write_text(json.dumps({"t_s": t, "frames": rows}))
    path = folder / "seq.toml"
    path.write_text('sample = "2x2-nonlinear"\n[measurement]\nsource = "vision"\n[sim]\nmotion_dt_ms = 1.0\n'
                    '[sequence]\ngenerator = "file"\nfile = "frames.json"\nduration_s = 0.2\n'
                    f"compensate_lag = {str(compensate).lower()}\n")
    return path


@pytest.mark.parametrize("compensate", [False, pytest.param(True, marks=pytest.mark.slow)])  # True: ~30 s (a twin)
def test_a_sequence_plays_on_the_rig_s_wall_clock_and_each_capture_is_scored_at_its_timestamp(srv, tmp_path,
                                                                                              compensate):
    """``run_sequence`` on a :class:`RigBackend`: the static pass measures each frame at rest,
    (with the lag compensation) the scenario's twin gives the response, the schedule streams at
    30 fps, and each capture is scored against the target at the instant its cameras stamped (the
    stand-in measure reads the applied volts through the model, so the score can be checked)."""
    from metatwin.control.coupling import LinearModel
    from metatwin.control.measurement import Reading
    from metatwin.control.plants import scenario_feasible_set
    from metatwin.control.scenario import load_scenario
    from metatwin.control.sequences.run import run_sequence

    scn = load_scenario(_frames_scenario(tmp_path, compensate))
    rng = np.random.default_rng(1)
    c = rng.normal(0.0, 0.4, (SAMPLE.n_nodes, SAMPLE.n_ports))
    c -= c.mean(axis=1, keepdims=True)
    model = LinearModel(SAMPLE.name, c, np.zeros(SAMPLE.n_ports), np.zeros(SAMPLE.n_nodes), "test")

    def measure(frame: Frame) -> Reading:
        return Reading(model.predict_mm(frame.volts), np.ones(SAMPLE.n_nodes, dtype=bool))

    class Log:
        def text(self, *a: object) -> None: ...

        def at_time(self, *a: object) -> None: ...

    seen = []
    before = _status(srv)
    with _rig(srv) as rig:
        out = run_sequence(scn, rig, measure, model, scenario_feasible_set(scn), SAMPLE, Log(),
                           lambda name, ev, frame: seen.append(ev), None)
        acks = list(rig.stream_acks)
    after = _status(srv)
    seq, frames = out["sequence"], out["frames"]
    assert seq["clock"] == "wall" and seq["frames"] == len(frames) == 6 and len(seen) == 6
    targets = scn.sequence.targets
    for k, (f, ev) in enumerate(zip(frames, seen, strict=True)):
        assert f["t_s"] == pytest.approx(k / FPS) and abs(f["switched_t_s"] - k / FPS) < 0.02
        assert ev.t_s == f["capture_t_s"] and -1e-3 < f["capture_t_s"] - (k + 1) / FPS < 0.02
        want = np.abs(model.predict_mm(ev.applied_v) - targets(SAMPLE, np.array([ev.t_s]))[0]).max() / SAMPLE.length_mm
        assert f["max_abs_error"] == pytest.approx(want, rel=1e-9)
        assert f["static_max_abs_error"] is not None
        assert f["target_t_s"] == pytest.approx((k + int(compensate)) / FPS)
    assert len(acks) == 6 and (not compensate or seq["lag_compensation"]["validation"]["step_mm"] > 0)
    assert abs((acks[-1][1] - acks[0][1]) * 1e3 / 5 - 1e3 / FPS) < 2.0
    assert _safe(srv.state())  # the stream ends in the safe state
    assert after["stream_stalls"] == before["stream_stalls"]


class _ClockedPlant:
    """A plant on a clock that records what switches it (for the HIL path)."""

    n_ports = SAMPLE.n_ports
    limits = Limits()

    def __init__(self) -> None:
        self.timed: list[np.ndarray] = []
        self.advanced_ms = 0.0

    def apply(self, volts):
        return np.asarray(volts, dtype=float)

    def apply_timed(self, volts):
        self.timed.append(np.asarray(volts, dtype=float))
        return self.timed[-1]

    def advance(self, dt_ms):
        self.advanced_ms += dt_ms

    def static_dz_mm(self):
        return np.zeros(SAMPLE.n_nodes)

    def capture(self):
        image = np.zeros((4, 4, 3), dtype=np.uint8)
        return Frame(image, image, np.zeros(SAMPLE.n_ports), 0.0, 0.0)

    def reset(self):
        return None

    def close(self):
        return None


def test_hil_switches_the_plant_s_clock_with_stream_frames():
    from metatwin.rig.hil import open_hil

    plant = _ClockedPlant()
    with open_hil(plant, SAMPLE.name, watchdog_ms=2000) as hil:
        v = np.array([0.2, 0, 0, 0, 0, 0, 0.1, 0])
        applied = hil.apply_timed(v)
        ack = hil.client.last_ack
        assert ack.t_s is not None and hil.client._last_command["type"] == "stream"
        assert "stall_ms" not in hil.client._last_command  # the twin's clock is not the wall clock
        assert np.allclose(plant.timed[-1], applied) and np.allclose(applied, v, atol=6.0 / 4096)
        hil.advance(33.3)
        assert plant.advanced_ms == pytest.approx(33.3)
        time.sleep(0.3)  # no stall timer: the frame holds until the watchdog
        assert hil.client.holding()


@pytest.mark.slow  # ~1-2 min: a twin for the replayed scene and the response, the stereo pipeline
def test_metatwin_run_plays_a_sequence_on_an_emulated_rig(tmp_path):
    """``metatwin run SEQ.toml --backend rig`` against ``metatwin rig serve --emulate`` with the
    flat twin scene replayed as the cameras: the run streams the schedule, measures every shot
    with the stereo pipeline, and leaves the device safe."""
    import cv2

    from metatwin.control.coupling import LinearModel, save_model
    from metatwin.control.plants import calibration_for, open_twin_for
    from metatwin.control.scenario import load_scenario
    from metatwin.rig.auth import load_key, new_key, write_key

    path = _frames_scenario(tmp_path, True)
    scn = load_scenario(path)
    with open_twin_for(scn, perturbed=False) as twin:
        twin.reset()
        frame = twin.capture()
    replay = tmp_path / "replay"
    replay.mkdir()
    for side, image in (("left", frame.left), ("right", frame.right)):
        cv2.imwrite(str(replay / f"{side}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    cal = calibration_for(scn, "twin", tmp_path)
    rng = np.random.default_rng(2)
    c = rng.normal(0.0, 0.4, (SAMPLE.n_nodes, SAMPLE.n_ports))
    c -= c.mean(axis=1, keepdims=True)
    save_model(LinearModel(SAMPLE.name, c, np.zeros(SAMPLE.n_ports), np.zeros(SAMPLE.n_nodes), "test"),
               tmp_path / "model.json")
    key_file = write_key(tmp_path / "rig.key", new_key())
    with start_server(SAMPLE.name, watchdog_ms=1000, state_file=tmp_path / "state.json", stderr=subprocess.DEVNULL,
                      key=load_key(key_file)) as srv:
        res = subprocess.run(
            [sys.executable, "-m", "metatwin.control.cli", "run", str(path), "--backend", "rig", "--rig", srv.address,
             "--rig-key", str(key_file), "--json", "--quiet", "--out", str(tmp_path / "run"),
             "--set", f"model.file={tmp_path / 'model.json'}", "--set", f"measurement.calibration={cal}",
             "--set", f"hil.cameras={replay}", "--set", "model.source=vision"],
            capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, res.stderr[-2000:]
        with RigClient(srv.host, srv.port, MATRIX, Limits(), role="monitor", key=srv.key) as mon:
            status = mon.status()
        final = srv.state()
    summary = json.loads(res.stdout)
    seq = summary["sequence"]
    assert summary["backend"] == "rig" and seq["clock"] == "wall" and len(summary["frames"]) == 6
    assert seq["switch_late_ms"]["median"] < 0.5e3 / FPS  # the stream keeps its rate, the cameras or not
    assert seq["capture_late_ms"]["max"] > 0
    assert all(f["static_max_abs_error"] is not None and np.isfinite(f["max_abs_error"]) for f in summary["frames"])
    assert _safe(final) and status["safe"] and status["stream_stalls"] == 0
