"""Scenario files: the shipped experiments, --set overrides, and one-line errors (exit code 2)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from metatwin.control.cli import main
from metatwin.control.scenario import CONTROLLERS, load_scenario
from metatwin.core.errors import ConfigError

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
BASE = SCENARIOS / "4x4_baseline.toml"


def test_the_papers_experiments_are_shipped_and_load():
    names = sorted(p.name for p in SCENARIOS.glob("*.toml"))
    for part in ("baseline", "_magnet", "_mass", "_cut", "2x2"):
        assert any(part in n for n in names), (part, names)
    for path in SCENARIOS.glob("*.toml"):
        scn = load_scenario(path)
        assert set(scn.controllers) == set(CONTROLLERS)
        assert scn.perturbed == any(k in path.name for k in ("magnet", "mass", "cut"))
    shift = load_scenario(next(SCENARIOS.glob("*_magnet*.toml")))
    assert (shift.field.dx_mm, shift.field.dy_mm, shift.field.dtheta_deg) == (8.0, 12.0, 15.0)
    assert load_scenario(next(SCENARIOS.glob("*_cut*.toml"))).perturbation.cut
    assert load_scenario(next(SCENARIOS.glob("*_mass*.toml"))).perturbation.mass_mg > 0
    assert load_scenario(next(SCENARIOS.glob("2x2*.toml"))).sample == "2x2-nonlinear"


def test_set_overrides_any_key_and_the_resolved_scenario_lists_everything():
    scn = load_scenario(BASE, {"target.shape": "saddle", "experiment.max_iterations": "3",
                               "controllers": '["model", "broyden"]', "measurement.source": "truth",
                               "perturbation.cut": "row1.2,col0.1", "camera.noise": "off", "seed": "7"})
    assert scn.target.shape == "saddle" and scn.experiment.max_iterations == 3
    assert scn.controllers == ("model", "broyden") and scn.measurement.source == "truth"
    assert scn.perturbation.cut == ("row1.2", "col0.1") and dict(scn.camera) == {"noise": "off"}
    assert scn.seed == 7
    resolved = scn.to_dict()
    for section in ("field", "perturbation", "target", "model", "measurement", "limits", "experiment", "broyden"):
        assert section in resolved
    assert resolved["broyden"]["max_evaluations"] == 10 and resolved["limits"]["max_current_ma"] == 27.5


@pytest.mark.parametrize(("key", "value", "expect"), [
    ("target.shape", "cube", ["'target.shape'", "'cube'", "dome", "saddle"]),
    ("target.amplitude", "0.9", ["'target.amplitude'", "0.9", "[-0.5, 0.5]"]),
    ("experiment.max_iterations", "2.5", ["'experiment.max_iterations'", "2.5", "an integer"]),
    ("measurement.source", "sonar", ["'measurement.source'", "'sonar'", "vision", "truth"]),
    ("targte.shape", "dome", ["unknown key 'targte'", "target"]),
    ("target.shap", "dome", ["unknown key 'target.shap'", "target.shape"]),
    ("perturbation.cut", "row9.9", ["'perturbation.cut'", "'row9.9'", "row0.0"]),
    ("controllers", '["model", "magic"]', ["'controllers'", "'magic'", "broyden"]),
    ("limits.max_volts", "-5", ["'limits.max_volts'", "-5", "limits.min_volts"]),
    ("sample", "5x5", ["'sample'", "'5x5'", "4x4"]),
    ("experiment.fd_step_v", "3", ["experiment.fd_step_v", "(0, 0.5]"]),
])
def test_bad_values_name_the_file_the_key_the_value_and_what_is_allowed(key, value, expect):
    with pytest.raises(ConfigError) as err:
        load_scenario(BASE, {key: value})
    msg = str(err.value)
    assert "4x4_baseline.toml" in msg and "\n" not in msg
    for part in expect:
        assert part in msg, (part, msg)


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("sample = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_scenario(bad)
    nomass = tmp_path / "nomass.toml"
    nomass.write_text("[perturbation]\nmass_mg = 2.0\n")
    with pytest.raises(ConfigError, match=r"nomass\.toml.*perturbation\.mass_beam"):
        load_scenario(nomass)


def test_cli_reports_one_line_and_exit_code_2(capsys):
    assert main(["run", str(BASE), "--set", "target.shape=cube"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("metatwin: error:") and "'cube'" in err[0]
    assert "Traceback" not in err[0]
    assert main(["run", "nowhere.toml"]) == 2
    assert "nowhere.toml: no such scenario file" in capsys.readouterr().err
    assert main(["run", str(BASE), "--set", "novalue"]) == 2
    assert "key=value" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(BASE), "--backend", "moon"])
    assert exit_info.value.code == 2


def test_rig_backend_without_address_is_refused_before_anything_is_written(capsys, tmp_path):
    out = tmp_path / "run"
    assert main(["run", str(BASE), "--backend", "rig", "--out", str(out)]) == 2
    assert "--rig HOST:PORT" in capsys.readouterr().err
    assert not out.exists()


def test_sim_table_selects_the_twin_model_and_bad_sim_keys_name_the_file(tmp_path):
    """The ``[sim]`` table is checked when the scenario is parsed: an unknown key, or a model
    that is not registered (the error lists the registered ones)."""
    from metatwin.control.scenario import sim_settings

    scn = load_scenario(BASE, {"sim.model": "corot", "sim.piece_mm": "1.5"})
    sim = sim_settings(scn.sim, "x")
    assert (sim.model, sim.piece_mm) == ("corot", 1.5)
    assert scn.to_dict()["sim"] == {"model": "corot", "piece_mm": 1.5}
    with pytest.raises(ConfigError, match=r"4x4_baseline.toml \[sim\]: unknown key 'bogus'"):
        load_scenario(BASE, {"sim.bogus": "1"})
    with pytest.raises(ConfigError, match=r"\[sim\]: sim.model must be one of 'corot', 'superelement', got 'fem'"):
        load_scenario(BASE, {"sim.model": "fem"})


def test_material_tables_set_the_sample_as_made_and_bad_keys_name_the_file(tmp_path):
    from metatwin.control.plants import scenario_feasible_set

    scn = load_scenario(SCENARIOS / "4x4_baseline.toml",
                        {"pi.young_gpa": "3.1", "pi.thickness_um": "8", "au.resistivity_ohm_m": "5.8e-8"})
    sample = scn.sample_spec()
    assert (sample.pi.young_gpa, sample.pi.thickness_um, sample.au.resistivity_ohm_m) == (3.1, 8.0, 5.8e-8)
    resolved = scn.to_dict()
    assert resolved["pi"] == {"thickness_um": 8, "young_gpa": 3.1} and resolved["au"] == {"resistivity_ohm_m": 5.8e-8}
    (tmp_path / "scenario.json").write_text(json.dumps(resolved))
    again = load_scenario(tmp_path / "scenario.json")
    assert again.sample_spec() == sample and again.to_dict() == {**resolved, "path": again.path}
    # twice the resistivity halves the current per volt: the feasible set sees the sample as made
    nominal = scenario_feasible_set(load_scenario(SCENARIOS / "4x4_baseline.toml"))
    assert scenario_feasible_set(scn).current_matrix_ma_per_v == pytest.approx(
        nominal.current_matrix_ma_per_v / 2, rel=1e-9)
    with pytest.raises(ConfigError, match=r"4x4_baseline.toml \(with --set\).*unknown key 'pi.young'"):
        load_scenario(SCENARIOS / "4x4_baseline.toml", {"pi.young": "3"})
    with pytest.raises(ConfigError, match=r"pi.thickness_um must be a positive"):
        load_scenario(SCENARIOS / "4x4_baseline.toml", {"pi.thickness_um": "-1"})


@pytest.mark.parametrize("name", sorted(p.name for p in SCENARIOS.glob("*.toml")))
def test_a_resolved_scenario_json_loads_as_the_same_scenario(tmp_path, name):
    scn = load_scenario(SCENARIOS / name)
    (tmp_path / "scenario.json").write_text(json.dumps(scn.to_dict()))
    again = load_scenario(tmp_path / "scenario.json")
    assert again.to_dict() == {**scn.to_dict(), "path": again.path}
    (tmp_path / "bad.json").write_text("[1]")
    with pytest.raises(ConfigError, match=r"bad.json: expected a resolved scenario"):
        load_scenario(tmp_path / "bad.json")
