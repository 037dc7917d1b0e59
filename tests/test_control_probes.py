"""An iteration's finite-difference probes in worker processes, each with its own twin: the same
states (within the settle tolerance) as the probes measured one after the other on the plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from metatwin.control.evaluate import MeasuredPlant
from metatwin.control.experiment import central_pair
from metatwin.control.measurement import truth_measure
from metatwin.control.plants import open_twin_for, scenario_feasible_set
from metatwin.control.probes import ProbePool, probe_pool_for
from metatwin.control.scenario import load_scenario
from metatwin.core.errors import ConfigError
from metatwin.twin.backend import TwinState

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _scenario(**extra: str):
    return load_scenario(SCENARIOS / "2x2_nonlinear.toml", {"measurement.source": "truth", **extra})


def test_a_twin_goes_on_from_another_twins_snapshot():
    scn = _scenario()
    a, b = open_twin_for(scn, perturbed=True), open_twin_for(scn, perturbed=True)
    a.apply(np.array([3.0, 0.0, 0.0, 3.0, 0.0, 2.0, 1.0, 0.0]))
    b.restore(a.snapshot())
    assert np.array_equal(b.node_dz_mm(), a.node_dz_mm()) and np.array_equal(b.beam_current_ma, a.beam_current_ma)
    v = np.array([3.0, 0.1, 0.0, 3.0, 0.0, 2.0, 1.0, 0.0])  # a probe from there: the same state on both
    a.apply(v)
    b.apply(v)
    assert np.allclose(b.node_dz_mm(), a.node_dz_mm(), atol=1e-9)
    s = a.snapshot()
    with pytest.raises(ConfigError, match="does not fit this twin"):  # another sample's state
        b.restore(TwinState(s.q[:-6], s.volts, s.current))


def test_parallel_probes_reach_the_states_of_the_sequential_ones():
    scn = _scenario()
    fs = scenario_feasible_set(scn)
    target = np.array([1.0, -0.5, 0.8, 0.2])
    base = np.array([2.5, 0.5, 1.0, 3.0, 0.5, 2.0, 1.5, 1.0])
    pairs = [central_pair(base, j, 0.05, fs.lower_v, fs.upper_v) for j in range(base.size)]

    def plant(probes=None):
        twin = open_twin_for(scn, perturbed=True)
        mp = MeasuredPlant(twin, truth_measure, fs, target, 25.0, probes=probes)
        mp.evaluate(base)
        return mp, twin

    seq, _ = plant()
    want = seq.evaluate_many(pairs)
    with ProbePool(scn, 2) as pool:
        par, twin = plant(pool)
        before = twin.node_dz_mm()
        got = par.evaluate_many(pairs)
        assert np.array_equal(twin.node_dz_mm(), before)  # the plant itself stays at the base
    assert [e.index for e in got] == list(range(1, 1 + 2 * base.size)) and all(e.kind == "probe" for e in got)
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(g.applied_v, w.applied_v)
        assert np.allclose(g.dz_mm, w.dz_mm, atol=2e-3), (g.dz_mm, w.dz_mm)  # settle tolerance: 1 um

    def grad(evs):
        return np.array([(evs[2 * j + 1].loss - evs[2 * j].loss) / 0.1 for j in range(base.size)])

    assert np.allclose(grad(got), grad(want), rtol=0.02, atol=2e-5)


def test_the_run_opens_a_pool_only_where_it_pays():
    assert probe_pool_for(_scenario(**{"experiment.workers": "1"}), "twin", truth_measure, None) is None
    assert probe_pool_for(_scenario(**{"experiment.workers": "2"}), "hil", truth_measure, None) is None
    assert probe_pool_for(_scenario(**{"experiment.workers": "2", "controllers": '["model", "broyden"]'}),
                          "twin", truth_measure, None) is None
    with pytest.raises(ConfigError, match=r"experiment.workers must be in 0\.\.64"):
        _scenario(**{"experiment.workers": "-1"})
    with pytest.raises(ConfigError, match="needs the run's calibration"):
        ProbePool(load_scenario(SCENARIOS / "2x2_nonlinear.toml"), 2)
