"""The three optical configurations on the twin, as shipped: top camera, stereo pair, every loop.

Slow (6-9 min a configuration on a 2-core machine). docs/optics.md lists the figures they print
(``metatwin run scenarios/3x3_optical_<x>.toml --json``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from metatwin.control.rrd import read_rrd
from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # a whole optical run: 6-9 min on 2 cores, more when they are shared
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("name", ["a", "b", "c"])
def test_spots_overlap_and_u5_held(name: str, tmp_path: Path) -> None:
    scn = load_scenario(ROOT / "scenarios" / f"3x3_optical_{name}.toml")
    out = run_scenario(scn, out_dir=tmp_path / name, progress=None)
    o = out.summary["optics"]
    length = scn.sample_spec().length_mm
    # the spots overlap (the top camera's distance below the beam radius), u5 is at its target by
    # the stereo pair within 1% of L, and the answer lies between the extremes that overlap them
    assert o["primary"] == "hybrid"
    assert o["spot_distance_mm"] < o["beam_radius_mm"]
    assert abs(o["u5_stereo_mm"] - o["u5_target_mm"]) <= 0.01 * length
    assert o["highest_u5_mm"] > o["u5_mm"] > o["lowest_u5_mm"]
    assert o["highest"]["overlap"] and o["lowest"]["overlap"]
    # the measured distance agrees with the geometric one within a tenth of the beam radius
    assert abs(o["spot_distance_mm"] - o["spot_distance_truth_mm"]) <= 0.1 * o["beam_radius_mm"]
    assert set(o["profiles"]) >= {"highest", "lowest", "optimised", "optimised_stereo_nodes"}
    rows = {r["controller"]: r for r in out.summary["controllers"]}
    assert set(rows) == {"model", "hybrid", "experiment", "broyden"}
    assert rows["broyden"]["spot_distance_mm"] < o["beam_radius_mm"]
    # the recording: the top camera's image with the spots found, the beams, both loss terms
    entities = {r.entity for r in read_rrd(out.rrd)}
    for e in ("/hybrid/top/image", "/hybrid/top/image/spots", "/hybrid/scene/beams", "/hybrid/metrics/optic",
              "/hybrid/metrics/shape", "/profiles/optimised"):
        assert e in entities or e.lstrip("/") in entities, e
    assert np.isfinite(o["u5_truth_mm"])
