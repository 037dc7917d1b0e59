"""The paper's hand tracking (Fig. 5a) on the twin and on HIL, at the scenario's defaults: stereo on
both sides, all eight gestures, the Jacobian-update loop; and the paper's SLSQP loop on two
gestures. Minutes each (the SLSQP one ~10 min): slow."""

from __future__ import annotations

from pathlib import Path

import pytest

from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario
from metatwin.twin.gestures import GESTURES

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "4x4_hand_tracking.toml"


def _check(summary: dict, n_gestures: int) -> None:
    t, frames = summary["tracking"], summary["frames"]
    assert t["frames"] == len(frames) == 5 * n_gestures + 1  # 2 fps over 2.5 s a gesture, and the rest pose
    assert frames[0]["gesture"] == "rest"
    assert all(f["iterations"] <= 3 for f in frames[1:]) and t["max_iterations"] <= 3  # the paper's <= 3
    assert all(f["max_abs_error"] < 0.02 for f in frames)  # the paper's 2% of L, measured ...
    assert t["true_max_abs_error"] < 0.02  # ... and true
    assert t["frames_with_lost_markers"] == 0 and t["clipped_targets"] == 0
    assert t["mean_wall_s_per_frame"] < 20.0  # the paper's ~20 s a frame


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("backend", ["twin", "hil"])
def test_the_default_scenario_tracks_eight_gestures_within_the_papers_numbers(tmp_path, backend):
    scn = load_scenario(SCENARIO)
    run = run_scenario(scn, backend=backend, out_dir=tmp_path, progress=None)
    assert run.summary["tracking"]["gestures"] == list(GESTURES) and run.summary["backend"] == backend
    assert run.summary["tracking"]["controller"] == "broyden"
    _check(run.summary, len(GESTURES))


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_the_papers_slsqp_loop_keeps_the_cap_and_descends(tmp_path):
    """The paper's SLSQP, warm from the last volts, within its 3 iterations (~100 measured
    evaluations) a frame: it descends (the loss of a typical frame falls below half its start)
    but does not reach 0.08 f_start, so its frames end at 1-4.5% of L (docs/tracking.md)."""
    scn = load_scenario(SCENARIO, {"tracking.controller": "experiment", "tracking.gestures": "little,grip"})
    run = run_scenario(scn, out_dir=tmp_path, progress=None)
    t, frames = run.summary["tracking"], run.summary["frames"]
    assert t["controller"] == "experiment" and t["frames"] == len(frames) == 11
    assert all(f["iterations"] <= 3 and f["evaluations"] <= 3 * 32 + 20 for f in frames[1:])
    ratios = sorted(f["loss"] / f["f_start"] for f in frames[1:])
    assert ratios[len(ratios) // 2] < 0.5
    assert t["max_abs_error"] < 0.06 and t["frames_with_lost_markers"] == 0
