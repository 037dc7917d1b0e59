"""Sequences: the ``[sequence]`` table's checks, the plan, the twin's clock and a played run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from metatwin.control.coupling import LinearModel
from metatwin.control.feasible import feasible_set
from metatwin.control.scenario import load_scenario
from metatwin.control.sequences.play import QUANTUM_V, plan, quantise_v
from metatwin.core.backend import Limits
from metatwin.core.errors import ConfigError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample

ROOT = Path(__file__).resolve().parents[1]


def _frames_file(folder: Path, n_nodes: int = 4, frames: int = 6, amp_mm: float = 0.6) -> Path:
    t = [k / 30 for k in range(frames)]
    rows = [[amp_mm * math.sin(math.pi * k / (frames - 1)) * s for s in (1.0, 0.5, 0.5, -0.5)[:n_nodes]]
            for k in range(frames)]
    path = folder / "frames.json"
    path.write_text(json.dumps({"t_s": t, "frames": rows}))
    return path


def _scenario(folder: Path, sequence: str) -> Path:
    path = folder / "seq.toml"
    path.write_text('sample = "2x2-nonlinear"\n[model]\nmethod = "sweep"\n[measurement]\nsource = "truth"\n'
                    f"[sequence]\n{sequence}\n")
    return path


@pytest.mark.parametrize(("sequence", "message"), [
    ("fps = -30.0", "key 'sequence.fps' got -30.0"),
    ("duration_s = 0.02", "key 'sequence.duration_s' got 0.02"),
    ('generator = "swirl"', "key 'sequence.generator' got 'swirl'"),
    ('generator = "file"', "key 'sequence.file' is empty"),
    ('generator = "file"\nfile = "frames.json"\n[sequence.params]\nx = 1', "key 'sequence.params' is set"),
    ('generator = "file"\nfile = "missing.json"', "cannot read"),
    ('mode = "sideways"', "key 'sequence.mode' got 'sideways'"),
])
def test_bad_sequences_are_one_line_errors(tmp_path, sequence, message):
    _frames_file(tmp_path)
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("(", r"\(")):
        load_scenario(_scenario(tmp_path, sequence))


def test_a_frames_file_must_fit_the_sample(tmp_path):
    _frames_file(tmp_path, n_nodes=3)
    with pytest.raises(ConfigError, match="expected at least 2 frames of 4 node values"):
        load_scenario(_scenario(tmp_path, 'generator = "file"\nfile = "frames.json"'))
    bad = {"t_s": [0, 0.1], "frames": [[0, 0, 0, 0], [0, float("nan"), 0, 0]]}
    (tmp_path / "frames.json").write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="finite values"):
        load_scenario(_scenario(tmp_path, 'generator = "file"\nfile = "frames.json"'))


def test_a_frames_file_is_interpolated_in_time(tmp_path):
    _frames_file(tmp_path)
    scn = load_scenario(_scenario(tmp_path, 'generator = "file"\nfile = "frames.json"\nduration_s = 0.2'))
    seq = scn.sequence
    s = get_sample("2x2-nonlinear")
    assert seq.config.n_frames == 6 and np.allclose(seq.times_s(), np.arange(6) / 30)
    mid = seq.targets(s, np.array([0.5 / 30]))[0]
    a, b = seq.targets(s, np.array([0.0, 1 / 30]))
    assert np.allclose(mid, (a + b) / 2)
    assert scn.to_dict()["sequence"]["n_frames"] == 6


def test_the_plan_keeps_the_volts_from_chattering_and_reports_reachability():
    s = get_sample("4x4")
    a = build_network(s).current_matrix
    fs = feasible_set(Limits(), [a])
    rng = np.random.default_rng(0)
    c = rng.normal(0, 0.3, (s.n_nodes, s.n_ports))
    c -= c.mean(axis=1, keepdims=True)  # only potential differences drive currents
    model = LinearModel("4x4", c, np.zeros(s.n_ports), np.zeros(s.n_nodes), "test")
    t = np.linspace(0, 1, 12)
    targets = np.outer(np.sin(2 * np.pi * t), c @ rng.uniform(-1, 1, s.n_ports) * 0.5)
    free = plan(model, targets, targets, s.length_mm, fs, 0.0)
    smooth = plan(model, targets, targets, s.length_mm, fs, 1e-2)
    assert free.volts.shape == (12, 16) and np.all(free.best_feasible_max_error < 1e-3)  # C reaches them
    jumps = [float(np.abs(np.diff(p.volts, axis=0)).sum()) for p in (free, smooth)]
    assert jumps[1] < 0.8 * jumps[0]
    assert np.array_equal(free.best_feasible_max_error, smooth.best_feasible_max_error)


def test_volts_are_quantised_to_the_pwm_step():
    v = np.array([0.0, 1.23456, 3.99999])
    q = quantise_v(v)
    assert np.all(np.abs(q - v) <= QUANTUM_V / 2 + 1e-12) and np.allclose(q / QUANTUM_V, np.round(q / QUANTUM_V))


def test_the_twin_on_a_clock_is_the_response_integrator_and_comes_to_rest_on_the_statics():
    """With ``sim.motion = newmark``, ``apply_timed`` + ``advance`` integrate the corotational
    Newmark dynamics of the time response (the same trajectory, step by step), and a held frame
    comes to rest on an equilibrium under its volts. (Not the quasi-static path's: the 2x2's slack
    legs have several stable states, and this step's dynamics end in another one, 0.22 mm lower
    at n0_0; the default, linearised motion stays on the path's, tests/test_twin_motion.py.)"""
    from metatwin.twin.backend import open_twin
    from metatwin.twin.dynamics_corot import integrate
    from metatwin.twin.mechanics import SimSpec
    from metatwin.twin.statics import corot_solver

    s = get_sample("2x2-nonlinear")
    dt = 1.0
    with open_twin(s, sim=SimSpec(motion="newmark", motion_dt_ms=dt)) as twin:
        a = twin.network.current_matrix
        q0 = twin._q.copy()
        v = np.array([0.6, 0.0, 0.0, 0.6, 0.0, 0.0, 0.0, 0.0])
        twin.apply_timed(v)
        motion = twin._motion
        nodes = twin.reduced.node_dof[:, 2]
        ref, _, _ = integrate(twin.reduced, a @ v, q0, motion.mass, motion.alpha, motion.beta, dt, 8, 1e-7)
        seen = []
        for _ in range(8):
            twin.advance(dt)
            seen.append(twin._displayed[nodes] - q0[nodes])
        assert np.allclose(np.array(seen), ref[1:], atol=1e-9)
        twin.advance(400.0)
        rest = twin._motion.q
        assert np.abs(twin._motion.state.v).max() < 1e-6  # at rest (mm/ms) ...
        polished = corot_solver.solve_static(twin.reduced, a @ v, rest).q
        assert np.abs(polished - rest)[nodes].max() < 1e-5  # ... on an equilibrium
        assert np.abs(twin.node_dz_mm() - twin.static_dz_mm()).max() > 0.1  # another stable state than the path's


def test_a_sequence_runs_through_metatwin_run(tmp_path):
    _frames_file(tmp_path, amp_mm=0.4)
    path = _scenario(tmp_path, 'generator = "file"\nfile = "frames.json"\nduration_s = 0.1')
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "metatwin.control.cli", "run", str(path), "--json", "--out",
                          str(out), "--quiet", "--set", "model.sweep_points=2", "--set", "sim.motion_dt_ms=1.0",
                          "--video", str(tmp_path / "clip.mp4")],
                         capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout)
    seq = summary["sequence"]
    assert {"frames", "fps", "device_s", "wall_s", "max_abs_error", "rms_error", "worst_frame", "lag_ms"} <= set(seq)
    assert seq["frames"] == 3 and len(summary["frames"]) == 3
    for f in summary["frames"]:
        assert {"t_s", "max_abs_error", "rms_error", "static_max_abs_error", "best_feasible_max_error"} <= set(f)
        assert 0 <= f["max_abs_error"] < 0.5
    from metatwin.control.rrd import read_rrd

    rows = [r for r in read_rrd(out / "run.rrd") if r.entity == "/sequence/metrics/max_error"]
    assert len(rows) == 3 and all("time" in r.times for r in rows)
    import cv2

    clip = cv2.VideoCapture(str(tmp_path / "clip.mp4"))  # rendered twin | target | error map
    assert clip.get(cv2.CAP_PROP_FRAME_COUNT) == 3 and clip.get(cv2.CAP_PROP_FRAME_WIDTH) == 960
    assert seq["video"] == str(tmp_path / "clip.mp4")


def test_video_is_refused_without_a_sequence(capsys):
    from metatwin.control.cli import main

    assert main(["run", str(ROOT / "scenarios" / "4x4_baseline.toml"), "--video", "x.mp4"]) == 2
    assert "--video: " in capsys.readouterr().err and not Path("x.mp4").exists()


def test_closed_mode_corrects_each_frame_at_rest_before_playing(tmp_path):
    """``sequence.mode = "closed"``: every frame is first corrected at rest by the Broyden loop
    (its evaluations logged under ``closed``), and the corrected schedule's static errors are no
    worse than the open plan's."""
    from metatwin.control.run import run_scenario

    _frames_file(tmp_path, amp_mm=0.4)
    path = _scenario(tmp_path, 'generator = "file"\nfile = "frames.json"\nduration_s = 0.1\ncompensate_lag = false')
    common = {"model.sweep_points": "2", "sim.motion_dt_ms": "1.0"}
    runs = {}
    for mode in ("open", "closed"):
        model = {"model.file": str(tmp_path / "open" / "coupling.json")} if mode == "closed" else {}
        scn = load_scenario(path, {**common, **model, "sequence.mode": mode, "sequence.evaluations_per_frame": "3"})
        runs[mode] = run_scenario(scn, out_dir=tmp_path / mode, progress=None).summary
    static = {m: [f["static_max_abs_error"] for f in runs[m]["frames"]] for m in runs}
    assert runs["closed"]["sequence"]["mode"] == "closed"
    assert max(static["closed"]) <= max(static["open"]) + 1e-4
    from metatwin.control.rrd import read_rrd

    closed = [r for r in read_rrd(tmp_path / "closed" / "run.rrd") if r.entity == "/closed/metrics/max_error"]
    assert 3 <= len(closed) <= 3 * 3  # at most evaluations_per_frame a frame


@pytest.mark.slow  # ~17 s: the same sequence twice, once through the emulated rig server
def test_a_sequence_plays_through_hil_as_on_the_twin(tmp_path):
    """``--backend hil``: the schedule travels the rig's client, server and emulated PCA9685 (12-bit
    duties) before it switches the twin on its clock; the frames match the twin run's within
    0.5% of L."""
    from metatwin.control.run import run_scenario

    _frames_file(tmp_path, amp_mm=0.4)
    path = _scenario(tmp_path, 'generator = "file"\nfile = "frames.json"\nduration_s = 0.1')
    runs = {}
    for backend in ("twin", "hil"):
        model = {"model.file": str(tmp_path / "twin" / "coupling.json")} if backend == "hil" else {}
        scn = load_scenario(path, {"model.sweep_points": "2", "sim.motion_dt_ms": "1.0", **model})
        runs[backend] = run_scenario(scn, backend=backend, out_dir=tmp_path / backend, progress=None).summary
    twin, hil = (runs[b]["frames"] for b in ("twin", "hil"))
    assert len(hil) == len(twin) == 3
    for a, b in zip(twin, hil, strict=True):
        assert abs(a["max_abs_error"] - b["max_abs_error"]) < 0.005
