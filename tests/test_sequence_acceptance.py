"""The shipped sequences played on the twin with ground truth: closed mode against each frame's
best feasible error, the lag compensation against playing the static plan as it is, and the drip
through HIL against the twin. Each run takes minutes (the impact tens of minutes on 2 cores):
all slow-marked; ``pytest -m slow -s tests/test_sequence_acceptance.py`` prints one line of
figures per run (fractions of L)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(4 * 3600)]


def _run(scenario: str, folder: Path, backend: str = "twin", **sets: str) -> dict:
    scn = load_scenario(SCENARIOS / scenario, {"measurement.source": "truth", **sets})
    summary = run_scenario(scn, backend=backend, out_dir=folder, progress=None).summary
    frames = summary["frames"]
    played = np.array([f["max_abs_error"] for f in frames])
    static = np.array([f["static_max_abs_error"] for f in frames])
    best = np.array([f["best_feasible_max_error"] for f in frames])
    seq = summary["sequence"]
    print(json.dumps({"scenario": scenario, "backend": backend, **sets, "frames": len(frames),
                      "played_max": float(played.max()), "played_mean": float(played.mean()),
                      "static_max": float(static.max()), "best_max": float(best.max()),
                      "played_minus_static_max": float(np.max(played - static)),
                      "static_minus_best_max": float(np.max(static - best)),
                      "lag_ms": seq["lag_ms"], "realtime_factor": seq["realtime_factor"],
                      "lag_compensation": seq.get("lag_compensation")}), flush=True)
    return summary


@pytest.mark.parametrize("scenario", ["1x8_droplet_drip.toml", "4x4_droplet_impact.toml"])
def test_closed_mode_reaches_each_frame_s_best_and_plays_near_its_statics(tmp_path, scenario):
    """Closed mode, lag compensated: every frame's static error within 1% of L of its best
    feasible error (or below it), and the played error within 2% of L of the static one."""
    summary = _run(scenario, tmp_path, **{"sequence.mode": "closed"})
    assert summary["sequence"]["frames"] == len(summary["frames"])
    for f in summary["frames"]:
        assert f["static_max_abs_error"] <= f["best_feasible_max_error"] + 0.01, f
        assert abs(f["max_abs_error"] - f["static_max_abs_error"]) <= 0.02, f


@pytest.mark.parametrize(("scenario", "sets"), [
    ("4x4_morph_sequence.toml", {"sequence.duration_s": "0.5"}),
    ("4x4_droplet_impact.toml", {}),
])
def test_the_lag_compensation_lowers_the_played_error(tmp_path, scenario, sets):
    """Open mode, with and without ``sequence.compensate_lag`` (:func:`_lower`)."""
    runs = {flag: _run(scenario, tmp_path / flag, **sets, **{"sequence.compensate_lag": flag})
            for flag in ("false", "true")}
    _lower(runs["true"], runs["false"])


def _lower(on: dict, off: dict) -> None:
    """The compensated run plays lower on average, and its worst excess over the static error
    (the lag's share; a pre-shaped frame may also play below its static error) is smaller."""
    played = {n: np.array([f["max_abs_error"] for f in s["frames"]]) for n, s in (("on", on), ("off", off))}
    excess = {n: np.array([f["max_abs_error"] - f["static_max_abs_error"] for f in s["frames"]])
              for n, s in (("on", on), ("off", off))}
    assert played["on"].mean() < played["off"].mean()
    assert excess["on"].max() < excess["off"].max()


def test_the_drip_through_hil_matches_the_twin_and_its_lag_compensation_pays(tmp_path):
    """The 1x8 drip (default mode): through HIL (12-bit duties) each frame's played error within
    0.5% of L of the twin run's, with the same frame count; and on the twin, the compensated
    schedule plays below the uncompensated one."""
    twin = _run("1x8_droplet_drip.toml", tmp_path / "twin")
    hil = _run("1x8_droplet_drip.toml", tmp_path / "hil", backend="hil",
               **{"model.file": str(tmp_path / "twin" / "coupling.json")})
    assert len(hil["frames"]) == len(twin["frames"]) == twin["sequence"]["frames"]
    for a, b in zip(twin["frames"], hil["frames"], strict=True):
        assert abs(a["max_abs_error"] - b["max_abs_error"]) < 0.005, (a, b)
    _lower(twin, _run("1x8_droplet_drip.toml", tmp_path / "plain", **{"sequence.compensate_lag": "false"}))
