"""The closed loops on the twin: the paper's finding, reproduced on the perturbed scenarios.

Ground truth and no renders (``TruthOnly``) keep these to seconds; the full scenarios with all four
controllers are slow-marked (minutes), and so is the run through the stereo pipeline.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from metatwin.control.plants import TruthOnly, open_twin_for
from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def run_truth(name: str, tmp_path: Path, **overrides: str) -> dict[str, dict]:
    scn = load_scenario(SCENARIOS / f"{name}.toml", {"measurement.source": "truth", **overrides})
    with TruthOnly(open_twin_for(scn, perturbed=True)) as plant, \
            TruthOnly(open_twin_for(scn, perturbed=False)) as reference:
        run = run_scenario(scn, out_dir=tmp_path / name, progress=None, plant=plant, reference=reference)
    return {r["controller"]: r for r in run.summary["controllers"]}


def test_reference_twin_has_no_perturbation_and_the_plant_has_it(monkeypatch):
    import metatwin.twin.backend

    opened: list[dict] = []
    monkeypatch.setattr(metatwin.twin.backend, "open_twin", lambda sample, **kw: opened.append(kw) or kw)
    scn = load_scenario(SCENARIOS / "4x4_magnet_shift.toml", {"perturbation.cut": "row1.2",
                                                               "perturbation.mass_mg": "1.0",
                                                               "perturbation.mass_beam": "row2.1"})
    open_twin_for(scn, perturbed=True)
    open_twin_for(scn, perturbed=False)
    plant, ref = opened
    f, p = plant["field"], plant["perturbation"]
    assert (f.dx_mm, f.dy_mm, f.dtheta_deg) == (8.0, 12.0, 15.0)
    assert p.cut == ("row1.2",) and p.mass_mg == 1.0 and p.mass_beam == "row2.1"
    f, p = ref["field"], ref["perturbation"]
    assert (f.dx_mm, f.dy_mm, f.dtheta_deg) == (0.0, 0.0, 0.0)
    assert p.cut == () and p.mass_mg == 0.0
    assert ref["field"].model == plant["field"].model == "magnet"  # the same magnet, sample centred
    assert ref["field"].tesla == plant["field"].tesla


@pytest.mark.slow  # ~60 s: the 4x4's coupling model is identified on the twin first
def test_broyden_corrects_the_magnet_shift_within_ten_evaluations(tmp_path):
    rows = run_truth("4x4_magnet_shift", tmp_path, controllers='["model", "broyden"]')
    model, bro = rows["model"], rows["broyden"]
    assert model["max_abs_error"] > 0.02  # the model of the centred sample misses the shifted one
    assert bro["evaluations"] <= 10 and bro["max_abs_error"] < 0.02
    assert bro["max_abs_error"] < model["max_abs_error"] / 2


PAPER = ["4x4_baseline", "4x4_magnet_shift", "4x4_mass", "4x4_cut", "2x2_nonlinear"]


@pytest.mark.parametrize("name", [n if n.startswith("2x2") else pytest.param(n, marks=pytest.mark.slow)
                                  for n in PAPER])
def test_scenario_reproduces_the_papers_finding(name, tmp_path):
    """Model-driven clearly worse than the measured loops on the perturbed and nonlinear samples
    (on the 2x2 at least 5% of L, the paper ~8%); the experiment-driven loop within 3% (1% on the
    2x2); Broyden < 2% in <= 10 evaluations. (The 2x2 takes ~20 s: in the fast set.)"""
    rows = run_truth(name, tmp_path)
    model, exp, hyb, bro = (rows[c] for c in ("model", "experiment", "hybrid", "broyden"))
    assert exp["max_abs_error"] < (0.01 if name.startswith("2x2") else 0.03)
    assert hyb["max_abs_error"] < 0.03
    assert bro["evaluations"] <= 10 and bro["max_abs_error"] < 0.02
    if name != "4x4_baseline":
        assert model["max_abs_error"] > 2 * exp["max_abs_error"], (model["max_abs_error"], exp["max_abs_error"])
    if name.startswith("2x2"):
        assert model["max_abs_error"] > 0.05 and bro["max_abs_error"] < 0.01
    else:  # (where the model is right, Broyden stops at its first evaluation)
        assert exp["evaluations"] > 10 * bro["evaluations"]


@pytest.mark.slow
def test_stereo_measured_run_agrees_with_the_truth(tmp_path):
    """The vision path end to end: the loops measure with the stereo pipeline on rendered images;
    the measured errors agree with the true ones and Broyden still corrects the shifted sample."""
    scn = load_scenario(SCENARIOS / "4x4_magnet_shift.toml", {"controllers": '["model", "broyden"]'})
    run = run_scenario(scn, out_dir=tmp_path / "vision", progress=None)
    assert (run.folder / "calibration.yml").is_file()
    for row in run.summary["controllers"]:
        # (the model-driven answer to the saddle hides n1_3 from one camera: left out, reported)
        assert len(row["invalid_nodes"]) <= (1 if row["controller"] == "model" else 0), row["invalid_nodes"]
        assert abs(row["max_abs_error"] - row["true_max_abs_error"]) < 0.003  # 54 um on 18 mm
    bro = run.summary["controllers"][1]
    assert bro["true_max_abs_error"] < 0.02 and bro["evaluations"] <= 10


def test_a_mass_added_after_the_reference_counts_its_sag(tmp_path):
    """``perturbation.after_reference`` (the default): the plant's truth is measured from the
    intact sample's 0 V state, so at 0 V the mass's sag shows; without it, the plant's own 0 V
    state is the zero. The magnet shift (no current at 0 V) keeps the plant's own zero."""
    from metatwin.control.plants import perturb_after_reference

    over = {"measurement.source": "truth", "perturbation.mass_mg": "0.5", "perturbation.mass_beam": "row0.1"}
    for after in (True, False):
        scn = load_scenario(SCENARIOS / "2x2_nonlinear.toml",
                            {**over, "perturbation.after_reference": str(after).lower()})
        with TruthOnly(open_twin_for(scn, perturbed=True)) as plant, \
                TruthOnly(open_twin_for(scn, perturbed=False)) as reference:
            flat_from = perturb_after_reference(scn, plant, reference)
            plant.reset()
            dz = plant.capture().truth_dz_mm
            if after:
                assert flat_from is reference
                sag = plant.inner.rest_node_z_mm() - reference.inner.rest_node_z_mm()
                assert np.allclose(dz, sag) and sag.min() < -0.05  # the mass pulls its nodes down
            else:
                assert flat_from is None and np.abs(dz).max() < 1e-9
    scn = load_scenario(SCENARIOS / "4x4_magnet_shift.toml", {"measurement.source": "truth"})
    assert perturb_after_reference(scn, object(), object()) is None
