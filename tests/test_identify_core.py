"""The identification's parts that need no twin: the identifiability analysis on linear models
with a known answer, fit keys, the parameter file and its way into scenarios and run folders, the
fan-out map, a run folder's measurements read back, and the command's one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_control_fake import FakePlant

from metatwin.control.cli.main import main
from metatwin.control.identify.acquire import probe_volts, run_folder_drives
from metatwin.control.identify.analysis import analyse, format_monomial
from metatwin.control.identify.fanout import get_mapper
from metatwin.control.identify.keys import parse_fit
from metatwin.control.identify.paramfile import params_overrides, read_params, write_params
from metatwin.control.plants import scenario_feasible_set
from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario
from metatwin.core.errors import ConfigError
from metatwin.core.samples import get_sample

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "scenarios" / "4x4_baseline.toml"
SAMPLE = get_sample("4x4")


def _keys(text):
    return parse_fit(text, SAMPLE)


def test_a_scaling_law_is_reported_as_its_combination():
    """Heights that depend on B, E and h only through B / (E h^3) (log units: u_B - u_E - 3 u_h),
    plus a pose that enters on its own and one that does not enter at all."""
    rng = np.random.default_rng(0)
    keys = _keys("field.tesla,pi.young_gpa,pi.thickness_um,field.dx_mm,field.dy_mm")
    g = rng.normal(size=200)
    jac = np.column_stack([g, -g, -3 * g, rng.normal(size=200), np.zeros(200)])
    u = np.array([math.log(0.205), math.log(2.9), math.log(7.5), 3.0, 0.0])
    ana = analyse(jac, rng.normal(0, 1e-3, 200), keys, u, noise_mm=1e-3)
    assert list(ana.identified) == [False, False, False, True, False]
    assert len(ana.combinations) == 1
    combo = ana.combinations[0]
    assert combo.monomial and combo.exponents == {"field.tesla": 1.0, "pi.young_gpa": -1.0, "pi.thickness_um": -3.0}
    assert combo.expression == "field.tesla / (pi.young_gpa * pi.thickness_um^3)"
    assert combo.value == pytest.approx(0.205 / (2.9 * 7.5**3))
    assert ana.free == ("field.dy_mm",)
    # the identified pose's interval is the linear-regression one: t sigma sqrt((J'J)^-1) (sigma = noise floor)
    sigma = ana.sigma_mm
    expected = 1.97 * sigma / np.linalg.norm(jac[:, 3])
    assert ana.ci95[3] == pytest.approx(expected, rel=0.01)


def test_well_conditioned_parameters_are_all_identified_with_the_regression_intervals():
    rng = np.random.default_rng(1)
    keys = _keys("field.tesla,pi.young_gpa")
    jac = rng.normal(size=(300, 2)) * 0.5
    ana = analyse(jac, np.zeros(300), keys, np.zeros(2), noise_mm=1e-3)
    assert ana.identified.all() and not ana.combinations
    cov = 1e-6 * np.linalg.inv(jac.T @ jac)
    assert np.allclose(ana.ci95, 1.968 * np.sqrt(np.diag(cov)), rtol=2e-3)


def test_monomials_read_as_fractions():
    assert format_monomial({"a": 1.0, "b": -1.0}) == "a / b"
    assert format_monomial({"a": 0.5, "b": 1.0}) == "a^0.5 * b"
    assert format_monomial({"a": -2.0}) == "1 / a^2"


def test_fit_keys_expand_and_refuse():
    keys = parse_fit("field.tesla,perturbation.stiffness.*", SAMPLE, cut=("row1.2",))
    assert len(keys) == 1 + len(SAMPLE.beams) - 1
    assert "perturbation.stiffness.row1.2" not in {k.key for k in keys}
    for bad, msg in (("field.teslaa", "unknown parameter"), ("perturbation.stiffness.row9.9", "names no beam"),
                     ("", "no parameter")):
        with pytest.raises(ConfigError, match=msg):
            parse_fit(bad, SAMPLE)
    with pytest.raises(ConfigError, match="is cut"):
        parse_fit("perturbation.stiffness.row1.2", SAMPLE, cut=("row1.2",))


def test_the_parameter_file_round_trips_and_names_bad_keys(tmp_path):
    path = write_params(tmp_path / "p.toml", {"field": {"model": "magnet", "tesla": 0.2051},
                                             "pi": {"young_gpa": 2.9},
                                             "perturbation": {"stiffness": {"row1.2": 0.6}}}, ["a fit"])
    assert read_params(path) == {"field": {"model": "magnet", "tesla": 0.2051}, "pi": {"young_gpa": 2.9},
                                 "perturbation": {"stiffness": ["row1.2:0.6"]}}
    assert params_overrides(path)["perturbation.stiffness"] == "row1.2:0.6"
    bad = tmp_path / "bad.toml"
    bad.write_text("[pi]\nyoung = 3\n")
    with pytest.raises(ConfigError, match=r"bad.toml: unknown key 'pi.young'"):
        read_params(bad)
    bad.write_text("[camera]\nnoise = 'off'\n")
    with pytest.raises(ConfigError, match="unknown table 'camera'"):
        read_params(bad)


def test_a_scenario_takes_the_parameter_file_under_its_set_keys(tmp_path):
    params = write_params(tmp_path / "p.toml", {"field": {"tesla": 0.205, "dx_mm": 3.0}, "pi": {"young_gpa": 2.9},
                                                "perturbation": {"stiffness": {"row1.2": 0.6}}})
    scn = load_scenario(BASE, {"params": str(params), "pi.young_gpa": "3.1"})
    assert scn.field.tesla == 0.205 and scn.field.dx_mm == 3.0 and scn.perturbation.stiffness == ("row1.2:0.6",)
    assert scn.sample_spec().pi.young_gpa == 3.1  # --set over the file
    assert scn.params == str(params) and scn.to_dict()["params"] == str(params)
    named = tmp_path / "s.toml"
    named.write_text('params = "p.toml"\n' + BASE.read_text())  # (a top-level key: before the tables)
    assert load_scenario(named).field.tesla == 0.205  # relative to the scenario's folder
    again = load_scenario_json(tmp_path, scn)
    assert again.field.tesla == 0.205 and again.params == str(params)
    with pytest.raises(ConfigError, match="no such parameter file"):
        load_scenario(BASE, {"params": str(tmp_path / "missing.toml")})


def load_scenario_json(tmp_path, scn):
    out = tmp_path / "scenario.json"
    out.write_text(json.dumps(scn.to_dict()))
    return load_scenario(out)


def test_scenario_stiffness_takes_a_table_or_entries_and_checks_beams():
    assert load_scenario(BASE, {"perturbation.stiffness": "row1.2:0.6,col0.1:1.5"}).perturbation.stiffness == (
        "row1.2:0.6", "col0.1:1.5")
    assert load_scenario(BASE, {"perturbation.stiffness": '{"row1.2" = 0.6}'}).perturbation.stiffness == (
        "row1.2:0.6",)
    with pytest.raises(ConfigError, match=r"perturbation\.stiffness' got 'row9\.9'"):
        load_scenario(BASE, {"perturbation.stiffness": "row9.9:0.5"})
    assert load_scenario(BASE, {"perturbation.stiffness": "row1.2:0.6"}).perturbed


def test_a_run_folder_records_its_parameter_file_and_reads_back_as_drives(tmp_path):
    params = write_params(tmp_path / "p.toml", {"pi": {"young_gpa": 2.9}})
    scn = load_scenario(BASE, {"measurement.source": "truth", "experiment.max_iterations": "1",
                               "broyden.max_evaluations": "3", "target.amplitude": "0.03",
                               "controllers": '["model", "broyden"]', "params": str(params)})
    plant = FakePlant(gain=1.1)
    run = run_scenario(scn, out_dir=tmp_path / "run", progress=None, plant=plant, reference=FakePlant())
    rec = json.loads((run.folder / "summary.json").read_text())["params"]
    assert rec["file"] == str(params) and rec["content"] == {"pi": {"young_gpa": 2.9}} and len(rec["sha256"]) == 64
    drives = run_folder_drives(run.folder, scn, max_drives=40, heldout=1)
    n = len(plant.applied)
    assert drives.n_drives == n >= 3
    assert np.allclose(drives.volts_v, plant.applied)
    assert np.allclose(drives.dz_mm, [plant.shape_mm(v) for v in plant.applied], atol=1e-5)  # (float32 in the log)
    assert drives.restart.tolist() == [True, True] + [False] * (n - 2)  # each controller from 0 V
    assert drives.heldout.tolist() == [False] * (n - 1) + [True]


def test_probe_sets_reuse_the_coupling_drives_within_the_limits():
    feasible = scenario_feasible_set(load_scenario(BASE))
    for kind in ("lsq", "sweep", "walk"):
        fit, held = probe_volts(feasible, kind, 6, 2, np.random.default_rng(0), amplitude=0.5)
        assert len(fit) == 6 and len(held) == 2
        assert all(feasible.is_feasible(v) for v in fit + held)
    walk, _ = probe_volts(feasible, "walk", 6, 0, np.random.default_rng(0), walk_step_v=0.1)
    assert max(np.abs(np.diff(walk, axis=0)).max(axis=1)) < 0.6  # small steps


def test_the_fanout_maps_in_order():
    with get_mapper("serial") as serial, get_mapper("process", 2) as pool:
        items = [1.0, 4.0, 9.0]
        assert serial(math.sqrt, items) == pool(math.sqrt, items) == [1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match="unknown"):
        get_mapper("threads")


@pytest.mark.parametrize("argv, msg", [
    (["--fit", "field.teslaa"], "unknown parameter 'field.teslaa'"),
    (["--fit", "field.tesla", "--backend", "rig", "--truth-set", "field.tesla=0.2"], "--truth-set"),
    (["--fit", "field.tesla", "--truth-set", "limits.max_volts=3"], "not a twin parameter"),
    (["--fit", "field.tesla", "--out", "x.json"], "expected a .toml file"),
])
def test_the_command_refuses_with_one_line(argv, msg, capsys, tmp_path):
    args = ["identify", "--out", str(tmp_path / "p.toml"), *argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0]


def test_the_twin_commands_take_the_parameter_file_under_their_set(tmp_path, capsys):
    """``metatwin network --params``: the file's cut opens the beam, and ``--set`` goes over it."""
    params = write_params(tmp_path / "p.toml", {"perturbation": {"cut": ["row1.2"]}})
    assert main(["network", "--sample", "4x4", "--params", str(params), "--json"]) == 0
    beams = {b["name"]: b for b in json.loads(capsys.readouterr().out)["beams"]}
    assert beams["row1.2"]["open"] and not beams["row1.1"]["open"]
    assert main(["network", "--sample", "4x4", "--params", str(params), "--set", "perturbation.cut=col0.1",
                 "--json"]) == 0
    beams = {b["name"]: b for b in json.loads(capsys.readouterr().out)["beams"]}
    assert beams["col0.1"]["open"] and not beams["row1.2"]["open"]


def test_a_sweep_takes_the_parameter_file_in_every_case(tmp_path):
    """``metatwin sweep --params FILE`` is ``--set params=FILE`` (a TOML string) on every case."""
    from metatwin.control.sweep.cases import build_cases
    from metatwin.control.sweep.spec import load_sweep

    params = write_params(tmp_path / "p.toml", {"pi": {"young_gpa": 2.9},
                                                "perturbation": {"stiffness": {"row1.2": 0.6}}})
    spec = load_sweep(ROOT / "scenarios" / "sweeps" / "smoke.toml", {"params": json.dumps(str(params))})
    for case in build_cases(spec, tmp_path / "sweep"):
        assert case.scenario.sample_spec().pi.young_gpa == 2.9 and case.scenario.params == str(params)
        assert case.scenario.perturbation.stiffness == ("row1.2:0.6",)
