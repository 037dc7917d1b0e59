"""The scripts of examples/ run as a user runs them, and say what they claim."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
from test_control_fake import FakePlant

from metatwin.control import load_scenario, run_scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _run(script: str, *args: str, cwd: Path = ROOT) -> str:
    res = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True,
                         timeout=300, cwd=cwd, env={**os.environ, "MUJOCO_GL": "egl"})
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


def test_rehearse_cut_beam_shows_the_cut_moving_the_nodes_and_stopping_its_current():
    out = _run("rehearse_cut_beam.py", "--cut", "row1.2")
    rows = [line.split() for line in out.splitlines() if re.match(r"\s+n\d_\d ", line)]
    assert len(rows) == 16
    intact, cut = (np.array([float(r[k]) for r in rows]) for k in (1, 2))
    assert np.abs(intact).max() > 0.2  # the drive moves the surface ...
    assert np.abs(cut - intact).max() > 0.05  # ... and the cut changes the shape
    assert re.search(r"current in row1\.2: -?\d+\.\d+ mA intact, -?0\.000 mA cut", out)


def test_read_recording_turns_a_run_into_arrays(tmp_path):
    scn = load_scenario(ROOT / "scenarios" / "4x4_baseline.toml",
                        {"measurement.source": "truth", "experiment.max_iterations": "1",
                         "broyden.max_evaluations": "3", "target.amplitude": "0.03"})
    run = run_scenario(scn, out_dir=tmp_path / "run", progress=None, plant=FakePlant(gain=1.2),
                       reference=FakePlant())
    npz = tmp_path / "metrics.npz"
    out = _run("read_recording.py", str(tmp_path / "run"), "--npz", str(npz), cwd=tmp_path)
    data = np.load(npz)
    for row in run.summary["controllers"]:
        name = row["controller"]
        err = data[f"{name}/max_error"]
        assert err.shape == (row["evaluations"],)
        assert np.isclose(err.min(), row["max_abs_error"], atol=1e-12) or np.isclose(
            err[-1], row["max_abs_error"], atol=1e-12)
        assert data[f"{name}/measured_mm"].shape == (row["evaluations"], 16)
        assert f"{name:>10}: {row['evaluations']:4d} evaluations" in out
