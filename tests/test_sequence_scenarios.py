"""The shipped sequence scenarios: they load, have at least 10 frames at their defaults, stay in
the device's range, move no faster than the device follows, and play on the twin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario
from metatwin.core.samples import get_sample

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
SEQUENCES = sorted(p for p in SCENARIOS.glob("*.toml") if "sequence" in p.name or "droplet" in p.name)


def test_the_papers_sequences_are_shipped():
    names = {p.stem for p in SEQUENCES}
    assert {"1x8_droplet_drip", "4x4_morph_sequence", "8x8_morph_sequence", "4x4_droplet_impact",
            "8x8_droplet_impact"} <= names


@pytest.mark.parametrize("path", SEQUENCES, ids=lambda p: p.stem)
def test_each_sequence_fits_the_device(path):
    scn = load_scenario(path)
    seq = scn.sequence
    assert seq is not None and seq.config.n_frames >= 10 and seq.config.fps == 30.0
    s = get_sample(scn.sample)
    t = seq.targets(s)
    # within the device's reach: meshes to ~0.3 L, a single beam of the 1x8 array ~4.4 mm at the
    # current limit (docs/physics.md, Table 1)
    reach_mm = 3.5 if scn.sample == "1x8-beams" else 0.15 * s.length_mm
    assert np.abs(t).max() <= reach_mm
    # no node moves more than 0.04 L a frame: the device settles within ~2 frames (< 70 ms)
    assert np.abs(np.diff(t, axis=0)).max() <= 0.04 * s.length_mm


@pytest.mark.slow
@pytest.mark.parametrize("name", ["4x4_morph_sequence", "4x4_droplet_impact"])
def test_a_shipped_sequence_plays_on_the_twin(name, tmp_path):
    scn = load_scenario(SCENARIOS / f"{name}.toml", {"measurement.source": "truth", "sequence.duration_s": "0.4"})
    out = run_scenario(scn, out_dir=tmp_path / "run", progress=None)
    seq, frames = out.summary["sequence"], out.summary["frames"]
    assert seq["frames"] == 12 and len(frames) == 12
    assert all(f["best_feasible_max_error"] < 0.03 for f in frames)
    assert seq["max_abs_error"] < 0.1
