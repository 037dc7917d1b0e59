import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from metatwin.control.cli import main


def _run(*args):
    return subprocess.run([sys.executable, "-m", "metatwin.control.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_settle_json_keys(capsys):
    volts = ",".join(["2.0"] * 4 + ["0"] * 8 + ["2.0"] * 4)
    assert main(["settle", "--sample", "4x4", "--volts", volts, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["node_z_mm"]) == 16
    assert out["max_current_mA"] <= 27.5
    assert out["steps"] > 0 and out["wall_s"] > 0
    assert max(out["node_z_mm"]) > 0.5  # rows W->E and columns N->S lift the surface


def test_settle_overrides_change_the_answer(capsys):
    volts = ",".join(["1.0"] * 4 + ["0"] * 8 + ["1.0"] * 4)
    main(["settle", "--volts", volts, "--json"])
    base = np.array(json.loads(capsys.readouterr().out)["node_z_mm"])
    main(["settle", "--volts", volts, "--json", "--set", "field.tesla=0.3", "--set", "pi.young_gpa=3.0",
          "--set", "pi.thickness_um=8.0"])
    other = np.array(json.loads(capsys.readouterr().out)["node_z_mm"])
    assert np.abs(base - other).max() > 1e-3


@pytest.mark.parametrize(
    "args, needle",
    [
        (["settle", "--volts", "1,2"], "expected 16 port voltages"),
        (["settle", "--volts", ",".join(["nan"] + ["0"] * 15)], "finite"),
        (["settle", "--sample", "5x5"], "unknown sample '5x5'"),
        (["settle", "--set", "pi.colour=3"], "unknown key 'pi.colour'"),
        (["settle", "--set", "pi.young_gpa=abc"], "pi.young_gpa"),
        (["settle", "--volts", ",".join(["4"] + ["0"] * 15) + ",", "--set", "au.width_um=60"], "mA limit"),
        (["network", "--volts", "x"], "--volts"),
        (["settle", "--sample", "2x2-nonlinear", "--set", "perturbation.cut=row9.9"], "no beam named 'row9.9'"),
    ],
)
def test_bad_input_one_line_error_exit_2(args, needle):
    res = _run(*args)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_network_json(capsys):
    volts = ",".join(["1.0"] + ["0"] * 15)
    assert main(["network", "--sample", "4x4", "--volts", volts, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [p["name"] for p in out["ports"]][:2] == ["W0", "W1"]
    assert out["ports"][0]["volts"] == 1.0
    assert len(out["nodes"]) == 16
    beam = out["beams"][0]
    assert {"from", "to", "resistance_ohm", "current_mA"} <= set(beam)
    assert beam["from"] == "W0" and beam["to"] == "n0_0"
    assert beam["current_mA"] > 0


def test_export_loads_in_plain_mujoco(tmp_path, capsys):
    out = tmp_path / "model.xml"
    assert main(["export", "--sample", "2x2-nonlinear", "--out", str(out)]) == 0
    model = mujoco.MjModel.from_xml_path(str(out))
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)}
    assert {"left", "right"} <= names


def test_response_runs_on_the_twins_model_and_on_the_superelements_by_name(capsys):
    """``metatwin response`` steps the twin's own model (default: corotational); the superelement
    model, asked for by name, answers too, stiffer (a higher first mode)."""
    args = ["response", "--sample", "2x2-nonlinear", "--volts", "2,2,0,0,0,0,0,0", "--duration-ms", "10",
            "--dt-ms", "0.5", "--json"]
    assert main(args) == 0
    corot = json.loads(capsys.readouterr().out)
    assert corot["model"] == "corot" and len(corot["t_ms"]) == 21
    assert len(corot["node_dz_mm"]) == 21 and len(corot["node_dz_mm"][0]) == 4
    assert max(corot["final_dz_mm"]) > 1.0 and corot["f1_hz"] > 0
    assert main([*args, "--set", "sim.model=superelement"]) == 0
    sup = json.loads(capsys.readouterr().out)
    assert sup["model"] == "superelement" and sup["f1_hz"] > corot["f1_hz"]
    assert main(args[:-1]) == 0  # 10 ms is too short to settle: the text says why there is no settling time
    assert "still moving: run longer" in capsys.readouterr().out


def test_set_cuts_beams_by_name(capsys):
    """``--set perturbation.cut=a,b`` opens the named beams: no current flows in them."""
    assert main(["network", "--sample", "2x2-nonlinear", "--volts", "2,2,0,0,0,0,0,0", "--json",
                 "--set", "perturbation.cut=row0.1,col1.0"]) == 0
    beams = {b["name"]: b for b in json.loads(capsys.readouterr().out)["beams"]}
    assert beams["row0.1"]["open"] and beams["col1.0"]["open"] and not beams["row0.0"]["open"]
    assert beams["row0.1"]["current_mA"] == 0.0 and beams["col1.0"]["current_mA"] == 0.0
    assert max(abs(b["current_mA"]) for b in beams.values()) > 1.0


@pytest.mark.slow  # ~15 s: the bench's drives on the 4x4 and the 8x8, both models
def test_bench_twin_json_has_its_named_keys(capsys):
    """``metatwin bench twin --json`` (here one drive per size: a smoke test, not a timing)
    prints the settle-time medians (``settle_warm_4x4_s``, ...) and says which kernels ran."""
    from metatwin.twin import bench

    assert bench.main(json_out=True, repeats=1) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("settle_warm_4x4_s", "settle_flat_4x4_s", "ratio_8x8_over_4x4", "settle_jump_4x4_s",
                "settle_jump_8x8_s"):
        assert out[key] > 0, key
    assert out["settle_failures"] == 0
    assert out["model"] == "corot" and out["kernel"] in ("c", "jax") and out["kernel_lanes"] in (0, 2, 4)


def test_response_out_writes_its_json_and_a_rerun_recording_that_reads_back(tmp_path, capsys):
    """``metatwin response --out DIR``: DIR/response.json (the --json output) and DIR/response.rrd
    with every node's height at every sample on the ``time`` timeline, the moving nodes and the
    quasi-static equilibrium, and the summary."""
    from metatwin.control.rrd import has_blueprint, read_rrd

    out_dir = tmp_path / "resp"
    assert main(["response", "--sample", "2x2-nonlinear", "--volts", "2,2,0,0,0,0,0,0", "--duration-ms", "5",
                 "--dt-ms", "0.5", "--out", str(out_dir)]) == 0
    assert f"recording: {out_dir / 'response.rrd'}" in capsys.readouterr().out
    saved = json.loads((out_dir / "response.json").read_text())
    assert saved["rrd"] == str(out_dir / "response.rrd") and len(saved["t_ms"]) == 11
    rows = read_rrd(out_dir / "response.rrd")
    assert has_blueprint(out_dir / "response.rrd")
    n00 = sorted((r.times["time"], r.data["Scalars:scalars"][0]) for r in rows
                 if r.entity == "/response/node_dz/n0_0")
    assert [t for t, _ in n00] == [round(t * 1e6) for t in saved["t_ms"]]  # ns
    assert [v for _, v in n00] == pytest.approx([z[0] for z in saved["node_dz_mm"]], abs=1e-6)
    nodes = [r for r in rows if r.entity == "/response/shape/nodes"]
    assert len(nodes) == 11 and len(nodes[-1].data["Points3D:positions"]) == 4
    final = [r for r in rows if r.entity == "/response/shape/final"]
    assert final and final[0].static
    assert any(r.entity == "/events" and "corot model" in r.data["TextLog:text"][0] for r in rows)
