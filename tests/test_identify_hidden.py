"""The identification against hidden truths: a plant twin with parameters the fit does not see
(``--truth-set``: B = 0.205 T, E = 2.9 GPa, the sample at dx = 3 mm, dy = -2 mm, dtheta = 5 deg in
the magnet, beam row1.2 at 60% of its stiffness), measured by its truth (fast) and through the
stereo pipeline (slow), fitted from the nominal twin; then the fitted twin predicts held-out
drives, and its parameter file drives the twin's own commands."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from metatwin.control.cli.main import main
from metatwin.control.identify.paramfile import read_params

ROOT = Path(__file__).resolve().parent.parent
TRUTH = {"field.tesla": 0.205, "pi.young_gpa": 2.9, "field.dx_mm": 3.0, "field.dy_mm": -2.0,
         "field.dtheta_deg": 5.0}
DAMAGED, FACTOR = "row1.2", 0.6
TRUTH_SET = [a for k, v in TRUTH.items() for a in ("--truth-set", f"{k}={v}")] + [
    "--truth-set", f"perturbation.stiffness={DAMAGED}:{FACTOR}"]
POSE = ("field.dx_mm", "field.dy_mm", "field.dtheta_deg")


def _identify(tmp_path, capsys, fit, *extra, quiet=True, truth=tuple(TRUTH_SET)):
    out = tmp_path / "twin_params.toml"
    code = main(["identify", "--fit", fit, "--out", str(out), "--set", "field.model=magnet", *truth,
                 "--json", *(["--quiet"] if quiet else []), *extra])
    assert code == 0
    return json.loads(capsys.readouterr().out), out


def _value(report, key):
    """A key's fitted value: identified (with its interval) or not (the fit's point)."""
    return report["params"][key]["value"] if key in report["params"] else report["fitted"][key]


def _b_over_e(report):
    """B / E as the report fixes it: from both identified values, or from its combination, or
    (where it is fixed only together with more parameters) at the fit's point."""
    p = report["params"]
    if "field.tesla" in p and "pi.young_gpa" in p:
        return p["field.tesla"]["value"] / p["pi.young_gpa"]["value"]
    for combo in report["combinations"].values():
        e = combo["exponents"]
        if set(e) == {"field.tesla", "pi.young_gpa"} and e["field.tesla"] == -e["pi.young_gpa"]:
            return combo["value"] ** (1.0 if e["field.tesla"] > 0 else -1.0)
    return report["fitted"]["field.tesla"] / report["fitted"]["pi.young_gpa"]  # (fixed with many others)


def _check_recovery(report, damaged_tol=0.1):
    assert _b_over_e(report) == pytest.approx(TRUTH["field.tesla"] / TRUTH["pi.young_gpa"], rel=0.02)
    for key, tol in zip(POSE, (0.5, 0.5, 1.0), strict=True):
        assert abs(_value(report, key) - TRUTH[key]) <= tol, key
    assert _value(report, f"perturbation.stiffness.{DAMAGED}") == pytest.approx(FACTOR, rel=damaged_tol)
    # every identified value's interval holds the truth (to within round-off)
    for key, p in report["params"].items():
        truth = TRUTH.get(key, FACTOR if key.endswith(DAMAGED) else 1.0 if key.startswith("perturbation.") else None)
        if truth is not None:
            assert abs(p["value"] - truth) <= max(p["ci95"], 1e-6 * abs(truth)), key
    # the fitted twin predicts drives it was not fitted to, the nominal twin misses them by more
    assert report["heldout_max_abs_error"] < 0.02
    assert report["nominal_heldout_max_abs_error"] > 2 * report["heldout_max_abs_error"]


def test_hidden_truth_measured_by_its_truth(tmp_path, capsys):
    """Fast: a walk of small drives (cheap warm settles), the field, the modulus, the pose and the
    damaged beam's factor. The truth is exact, so the fit ends on it; what the report calls fixed
    is judged at the 10 um noise floor."""
    report, out = _identify(tmp_path, capsys,
                            "field.tesla,pi.young_gpa,field.dx_mm,field.dy_mm,field.dtheta_deg,"
                            f"perturbation.stiffness.{DAMAGED}",
                            "--set", "measurement.source=truth", "--probe-set", "walk", "--probes", "6",
                            "--heldout", "2", "--probe-amplitude", "0.15", "--walk-step-v", "0.25")
    _check_recovery(report)
    for key, value in TRUTH.items():  # on exact data every fitted value is the truth's
        assert report["fitted"][key] == pytest.approx(value, rel=1e-3, abs=1e-3)
    assert report["residual_rms_mm"] < 1e-5
    assert report["truth"]["field.tesla"] == 0.205
    tables = read_params(out)
    assert tables["field"]["model"] == "magnet"
    assert tables["perturbation"]["stiffness"][0].startswith(f"{DAMAGED}:")
    assert math.isclose(tables["pi"]["young_gpa"], report["fitted"]["pi.young_gpa"], rel_tol=1e-6)


@pytest.mark.slow
@pytest.mark.timeout(7200)
def test_hidden_truth_through_the_stereo_pipeline(tmp_path, capsys):
    """Slow (~20 min on a loaded 2-core machine): the rendered stereo pair measures the hidden twin
    (4 frames a probe) along a walk from near mid-range; every beam's factor is fitted with the
    field, the modulus and the pose (the gauge puts the beams' median at 1), the beams that read as
    intact are fixed and the rest fitted again, the damaged beam is found, and the fitted twin,
    applied with --params, settles a drive as the hidden twin does."""
    report, out = _identify(tmp_path, capsys,
                            "field.tesla,pi.young_gpa,field.dx_mm,field.dy_mm,field.dtheta_deg,perturbation.stiffness.*",
                            "--probe-set", "walk", "--probes", "48", "--heldout", "4", "--probe-amplitude", "0.1",
                            "--walk-step-v", "0.35", "--frames", "4", "--max-evaluations", "25", quiet=False)
    with capsys.disabled():  # the recovered values and intervals, on the terminal (pytest -s)
        print(json.dumps({k: report.get(k) for k in ("params", "combinations", "unidentified", "gauge", "screen",
                                                     "residual_rms_mm", "heldout_max_abs_error",
                                                     "nominal_heldout_max_abs_error", "optimizer", "wall_s")},
                         indent=1))
    _check_recovery(report)
    factors = {k.removeprefix("perturbation.stiffness."): _value(report, k) for k in report["fitted"]
               if k.startswith("perturbation.stiffness.")}
    assert min(factors, key=factors.get) == DAMAGED
    for beam, f in factors.items():  # the intact beams read as intact, within their intervals
        if beam != DAMAGED:
            key = f"perturbation.stiffness.{beam}"
            ci = (report["params"].get(key) or report["unidentified"].get(key) or {"ci95": 0.0})["ci95"]
            assert abs(f - 1.0) <= max(0.1, 2 * ci), (beam, f, ci)
    assert report["gauge"]["reference"].startswith("perturbation.stiffness.")
    assert read_params(out)["perturbation"]["stiffness"]
    volts = "4,0,2,0,0,3,0,1,0,0,4,0,2,0,0,3"
    heights = {}
    hidden = ["--set", "field.model=magnet", *[a.replace("--truth-set", "--set") for a in TRUTH_SET]]
    for name, args in (("fitted", ["--params", str(out)]), ("hidden", hidden),
                       ("nominal", ["--set", "field.model=magnet"])):
        assert main(["settle", "--sample", "4x4", "--volts", volts, "--json", *args]) == 0
        heights[name] = json.loads(capsys.readouterr().out)["node_z_mm"]
    miss = {k: max(abs(a - b) for a, b in zip(heights[k], heights["hidden"], strict=True)) / 18.0
            for k in ("fitted", "nominal")}
    with capsys.disabled():
        print("settle miss, fraction of L:", miss)
    assert miss["fitted"] < 0.02 and miss["nominal"] > miss["fitted"]


@pytest.mark.slow
def test_the_first_mode_separates_the_field_from_the_modulus(tmp_path, capsys):
    """Slow (~1 min): static shapes of small drives fix B / E only (the weight alone tells them
    apart, weakly); the plant's first mode at 0 V (the time response) fixes each."""
    base = ["--set", "measurement.source=truth", "--probe-set", "walk", "--probes", "6", "--heldout", "2",
            "--probe-amplitude", "0.15", "--walk-step-v", "0.25"]
    truth = ("--truth-set", "field.tesla=0.205", "--truth-set", "pi.young_gpa=2.9")
    static, _ = _identify(tmp_path, capsys, "field.tesla,pi.young_gpa", *base, truth=truth)
    assert not static["params"] and _b_over_e(static) == pytest.approx(0.205 / 2.9, rel=0.02)
    timed, _ = _identify(tmp_path, capsys, "field.tesla,pi.young_gpa", *base, "--measure-f1", truth=truth)
    assert set(timed["params"]) == {"field.tesla", "pi.young_gpa"}
    assert timed["params"]["field.tesla"]["value"] == pytest.approx(0.205, rel=0.02)
    assert timed["params"]["pi.young_gpa"]["value"] == pytest.approx(2.9, rel=0.02)
    assert timed["first_mode"]["fitted_hz"] == pytest.approx(timed["first_mode"]["measured_hz"], rel=1e-3)


@pytest.mark.slow
def test_a_run_folders_measurements_fit_the_twin(tmp_path, capsys):
    """Slow (~1 min): a run on a 2x2 whose E is 2.8 GPa, and the fit from its recording, started
    from 2.5 GPa: the slack 2x2's trials end on another branch than the load path, the fit goes
    on from the path's states and ends on the run's B / E; the file reproduces it."""
    run = tmp_path / "run"
    assert main(["run", str(ROOT / "scenarios" / "2x2_nonlinear.toml"), "--out", str(run),
                 "--set", "measurement.source=truth", "--set", 'controllers=["model", "broyden"]',
                 "--set", "pi.young_gpa=2.8", "--quiet", "--json"]) == 0
    capsys.readouterr()
    out = tmp_path / "from.toml"
    assert main(["identify", "--from", str(run), "--fit", "field.tesla,pi.young_gpa", "--set", "pi.young_gpa=2.5",
                 "--heldout", "1", "--out", str(out), "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["source"].startswith(f"run folder {run}")
    assert _b_over_e(report) == pytest.approx(0.224 / 2.8, rel=0.02)
    assert report["heldout_max_abs_error"] < 0.002 < report["nominal_heldout_max_abs_error"]
    assert read_params(out)["pi"]["young_gpa"] == pytest.approx(report["fitted"]["pi.young_gpa"], rel=1e-6)
