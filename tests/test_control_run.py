"""``metatwin run``: the run folder, the summary and the recording read back, on the fake plant (fast)
and, with small budgets and ground-truth measurement, on the twin through the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_control_fake import FakePlant

from metatwin.control.log import surface_available
from metatwin.control.rrd import has_blueprint, read_rrd
from metatwin.control.run import run_scenario, scenario_target
from metatwin.control.scenario import load_scenario
from metatwin.core.samples import get_sample

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "scenarios" / "4x4_baseline.toml"
KEYS = {"controller", "iterations", "evaluations", "max_abs_error", "rms_error", "wall_s"}


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    scn = load_scenario(BASE, {"measurement.source": "truth", "experiment.max_iterations": "2",
                               "broyden.max_evaluations": "5", "target.amplitude": "0.03"})
    out = tmp_path_factory.mktemp("run")
    plant = FakePlant(gain=1.2, alpha=0.05, scale_mm=1.0)  # the "perturbed" plant
    reference = FakePlant()  # what the model is identified on
    run = run_scenario(scn, out_dir=out, progress=None, plant=plant, reference=reference)
    return scn, run, plant, reference


def test_run_folder_holds_the_resolved_scenario_model_and_summary(fake_run):
    _, run, plant, reference = fake_run
    for name in ("scenario.json", "coupling.json", "summary.json", "run.rrd"):
        assert (run.folder / name).is_file(), name
    resolved = json.loads((run.folder / "scenario.json").read_text())
    assert resolved["experiment"]["max_iterations"] == 2 and resolved["measurement"]["source"] == "truth"
    coupling = json.loads((run.folder / "coupling.json").read_text())
    assert np.allclose(coupling["c_mm_per_v"], reference.c, atol=1e-9)  # identified on the reference
    summary = json.loads((run.folder / "summary.json").read_text())
    assert summary == json.loads(json.dumps(run.summary))
    assert [r["controller"] for r in summary["controllers"]] == ["model", "experiment", "hybrid", "broyden"]
    for row in summary["controllers"]:
        assert KEYS <= set(row)
        assert 0 <= row["max_abs_error"] < 1 and 0 <= row["rms_error"] <= row["max_abs_error"]
    rows = {r["controller"]: r for r in summary["controllers"]}
    assert rows["model"]["evaluations"] == 1 and rows["broyden"]["evaluations"] <= 5
    assert rows["experiment"]["iterations"] <= 2
    # every measured evaluation went to the plant; the reference only served the identification
    assert len(plant.applied) == sum(r["evaluations"] for r in summary["controllers"])
    assert len(reference.applied) == 48
    if surface_available():
        rep = rows["broyden"]["measured"]
        assert sum(rep["histogram"]["counts"]) == 441 and "surface_max_abs_error" in rep
        assert rows["broyden"]["true_max_abs_error"] == pytest.approx(rows["broyden"]["max_abs_error"])


def test_recording_reads_back_with_its_entities_and_values(fake_run):
    scn, run, plant, _ = fake_run
    rows = read_rrd(run.rrd)
    assert has_blueprint(run.rrd)
    entities = {r.entity for r in rows}
    for c in scn.controllers:
        for leaf in ("camera/left", "camera/right", "shape/target", "shape/measured", "shape/truth",
                     "metrics/loss", "metrics/max_error", "metrics/rms_error", "drive/volts",
                     "drive/currents", "events"):
            assert f"/{c}/{leaf}" in entities, (c, leaf)
    summary = {r["controller"]: r for r in run.summary["controllers"]}
    for c in scn.controllers:
        logged = sorted((r.evaluation, r.data["Scalars:scalars"][0]) for r in rows
                        if r.entity == f"/{c}/metrics/max_error")
        assert len(logged) == summary[c]["evaluations"]  # one value per measured evaluation
        assert [i for i, _ in logged] == list(range(len(logged)))
        assert any(v == pytest.approx(summary[c]["max_abs_error"], abs=1e-12) for _, v in logged)
    # the target nodes in 3D are the scenario's target; the images are JPEG
    target = scenario_target(scn, get_sample("4x4"))
    pts = next(r for r in rows if r.entity == "/model/shape/target").data["Points3D:positions"]
    assert np.allclose(np.asarray(pts)[:, 2], target, atol=1e-6)
    img = next(r for r in rows if r.entity == "/broyden/camera/left")
    assert img.data["EncodedImage:media_type"] == ["image/jpeg"]
    assert bytes(img.data["EncodedImage:blob"][0][:2]) == b"\xff\xd8"
    volts = [r for r in rows if r.entity == "/model/drive/volts"]
    assert np.allclose(volts[0].data["BarChart:values"][0]["buffer"], plant.applied[0])
    texts = " ".join(t for r in rows if "TextLog:text" in r.data for t in r.data["TextLog:text"])
    assert "model-driven inverse" in texts and "broyden:" in texts


def test_recording_is_on_disk_while_the_run_goes(tmp_path):
    """Rows are streamed to the file as they are logged: a crash loses nothing already logged."""
    from metatwin.control.evaluate import MeasuredPlant
    from metatwin.control.feasible import feasible_set
    from metatwin.control.log import RunLog
    from metatwin.core.backend import Limits
    from metatwin.core.network import build_network

    s = get_sample("4x4")
    log = RunLog(tmp_path / "run.rrd", s, ["model"], build_network(s).current_matrix)
    fake = FakePlant()
    fs = feasible_set(Limits(), [build_network(s).current_matrix])
    plant = MeasuredPlant(fake, fake.measure, fs, np.zeros(16), 18.0, name="model", sink=log)
    log.target("model", np.zeros(16))
    for k in range(3):
        plant.evaluate(np.full(16, 2.0) + 0.1 * k * np.sign(np.arange(16) - 7.5))
    log.rec.flush()
    # read before close: a second process, as after a crash
    code = ("from metatwin.control.rrd import read_rrd; import sys; rows = read_rrd(sys.argv[1]); "
            "print(sum(r.entity == '/model/metrics/loss' for r in rows))")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run.rrd")], capture_output=True,
                         text=True, timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    log.close()
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"


def test_cli_run_on_the_twin_prints_the_json_summary(tmp_path):
    """The real path: twin plant and unperturbed reference twin, small budgets, ground truth."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "metatwin.control.cli", "run", str(ROOT / "scenarios" / "2x2_nonlinear.toml"),
           "--json", "--out", str(out), "--set", "measurement.source=truth",
           "--set", "experiment.max_iterations=1", "--set", "broyden.max_evaluations=3",
           "--set", "model.n_probes=12"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout)
    assert summary["rrd"] == str(out / "run.rrd") and (out / "run.rrd").is_file()
    names = [r["controller"] for r in summary["controllers"]]
    assert names == ["model", "experiment", "hybrid", "broyden"]
    for row in summary["controllers"]:
        assert KEYS <= set(row) and 0 <= row["max_abs_error"] < 0.5 and row["wall_s"] > 0
    assert "[broyden] evaluation 1" in res.stderr  # progress on stderr


def test_on_the_rig_the_operator_perturbs_after_the_reference_and_c(tmp_path):
    """A rig run of a perturbed scenario: C is identified on the intact device first, then the
    device is set to 0 V and the operator is asked for the mass (and the magnet shift); the
    controllers start only after the answer. Without someone to ask, it is refused up front."""
    from metatwin.control.run import operator_step
    from metatwin.core.errors import ConfigError

    scn = load_scenario(ROOT / "scenarios" / "4x4_mass.toml",
                        {"measurement.source": "truth", "controllers": '["model"]',
                         "field.dx_mm": "8.0"})
    step = operator_step(scn, "rig")
    assert "mg on beam row" in step and "dx = 8 mm" in step
    assert operator_step(scn, "twin") == operator_step(scn, "hil") == ""
    plant = FakePlant()
    asked: list[tuple[str, int, bool]] = []
    run = run_scenario(scn, backend="rig", out_dir=tmp_path / "rig", progress=None, plant=plant,
                       pause=lambda s: asked.append((s, len(plant.applied), bool(np.all(plant.volts == 0)))))
    assert asked == [(step, 48, True)]  # after the 48 identification probes, at 0 V
    assert len(plant.applied) == 48 + 1  # then the model-driven evaluation
    assert run.summary["controllers"][0]["controller"] == "model"
    untouched = FakePlant()
    with pytest.raises(ConfigError, match="operator"):
        run_scenario(scn, backend="rig", out_dir=tmp_path / "refused", progress=None, plant=untouched)
    assert untouched.applied == [] and not (tmp_path / "refused").exists()


def test_the_cli_asks_the_operator_on_stderr_and_refuses_a_closed_stdin(monkeypatch, capsys):
    import io

    from metatwin.control.cli.run import ask_operator
    from metatwin.core.errors import ConfigError

    monkeypatch.setattr(sys, "stdin", io.StringIO("\n"))
    ask_operator("cut beam row1.2 open")
    assert "cut beam row1.2 open" in capsys.readouterr().err
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    with pytest.raises(ConfigError, match="stdin"):
        ask_operator("cut beam row1.2 open")
