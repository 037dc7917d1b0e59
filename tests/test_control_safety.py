"""No voltage outside the bounds and no beam current above the limit ever reaches a backend, whatever
an optimiser proposes: tried with adversarial optimisers in place of SLSQP and of the inverse."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_control_fake import FakePlant

import metatwin.control.broyden as broyden_mod
import metatwin.control.experiment as experiment_mod
from metatwin.control.broyden import BroydenConfig, run_broyden
from metatwin.control.coupling import identify_central
from metatwin.control.evaluate import MeasuredPlant
from metatwin.control.experiment import ExperimentConfig, run_experiment
from metatwin.control.feasible import feasible_set
from metatwin.control.inverse import InverseResult
from metatwin.control.targets import shape_target
from metatwin.core.backend import Frame, Limits
from metatwin.core.errors import MetatwinError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample

S4 = get_sample("4x4")
A = build_network(S4).current_matrix
LIMITS = Limits()


class Recorder:
    """Wraps a backend; records every vector handed to ``apply`` *before* any check of its own."""

    def __init__(self, inner: FakePlant) -> None:
        self.inner = inner
        self.seen: list[np.ndarray] = []

    n_ports = property(lambda self: self.inner.n_ports)
    limits = property(lambda self: self.inner.limits)

    def apply(self, volts: np.ndarray) -> np.ndarray:
        self.seen.append(np.array(volts, dtype=float, copy=True))
        return self.inner.apply(volts)

    def capture(self) -> Frame:
        return self.inner.capture()

    def reset(self) -> None:
        self.inner.reset()

    def close(self) -> None:
        self.inner.close()


def assert_all_safe(seen: list[np.ndarray]) -> None:
    assert seen, "nothing was applied"
    for v in seen:
        assert v.shape == (16,) and np.all(np.isfinite(v))
        assert np.all(v >= LIMITS.min_volts) and np.all(v <= LIMITS.max_volts), v
        assert np.max(np.abs(A @ v)) <= LIMITS.max_current_ma, np.max(np.abs(A @ v))


# proposals far outside the box, and inside it but far above the current limit
HOSTILE = [np.full(16, 100.0), np.full(16, -50.0), np.r_[np.full(4, 4.0), np.zeros(12)],
           np.r_[4.0, np.zeros(15)], np.tile([0.0, 4.0], 8), np.linspace(-10, 14, 16),
           np.r_[np.full(8, 4.0), np.zeros(8)]]


def test_hostile_vectors_are_unsafe_and_are_projected_before_apply():
    fs = feasible_set(LIMITS, [A], 0.99)
    assert any(np.max(np.abs(A @ np.clip(v, 0, 4))) > LIMITS.max_current_ma for v in HOSTILE)
    rec = Recorder(FakePlant())
    plant = MeasuredPlant(rec, rec.inner.measure, fs, np.zeros(16), 18.0)
    for v in HOSTILE:
        plant.evaluate(v)
    assert_all_safe(rec.seen)
    assert rec.inner.applied and len(rec.inner.applied) == len(HOSTILE)  # the fake's own check agreed


def test_nan_proposal_is_refused_and_nothing_is_applied():
    fs = feasible_set(LIMITS, [A], 0.99)
    rec = Recorder(FakePlant())
    plant = MeasuredPlant(rec, rec.inner.measure, fs, np.zeros(16), 18.0)
    with pytest.raises(MetatwinError, match="NaN"):
        plant.evaluate(np.r_[np.nan, np.zeros(15)])
    assert rec.seen == []


def test_experiment_loop_with_an_adversarial_optimiser_applies_only_safe_volts(monkeypatch):
    def adversary(fun, x0, jac, **kwargs):
        for v in HOSTILE:
            fun(v)
            jac(v)  # finite-difference probes around hostile points, too
        return SimpleNamespace(x=HOSTILE[0], message="adversary done")

    monkeypatch.setattr(experiment_mod, "so", SimpleNamespace(minimize=adversary))
    fs = feasible_set(LIMITS, [A], 0.99)
    rec = Recorder(FakePlant())
    plant = MeasuredPlant(rec, rec.inner.measure, fs, shape_target(S4, "dome", 0.05), 18.0)
    res = run_experiment(plant, HOSTILE[2], ExperimentConfig(max_iterations=20))
    assert len(rec.seen) == res.evaluations > 7 * 32
    assert_all_safe(rec.seen)


def test_broyden_with_an_adversarial_inverse_applies_only_safe_volts(monkeypatch):
    fs = feasible_set(LIMITS, [A], 0.99)
    model = identify_central(MeasuredPlant(FakePlant(), FakePlant().measure, fs, np.zeros(16), 18.0), fs, "4x4")
    proposals = iter(HOSTILE * 3)

    def adversary(*args, **kwargs):
        v = next(proposals)
        return InverseResult(v, np.zeros(16), np.zeros(16), 0.0, 0.0, 0.0, 1, True, "", 0.0)

    monkeypatch.setattr(broyden_mod, "solve_inverse", adversary)
    rec = Recorder(FakePlant())
    plant = MeasuredPlant(rec, rec.inner.measure, fs, shape_target(S4, "dome", 0.05), 18.0)
    res = run_broyden(plant, model, HOSTILE[0], BroydenConfig(max_evaluations=10))
    assert res.evaluations == len(rec.seen) >= 5
    assert_all_safe(rec.seen)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(min_value=-1e3, max_value=1e3, allow_nan=False), min_size=16, max_size=16),
       st.sampled_from([0.9, 0.99, 1.0]))
def test_projection_always_lands_in_the_feasible_set(volts, margin):
    cut = build_network(S4, cut=("row1.2",)).current_matrix
    fs = feasible_set(LIMITS, [A, cut], margin)
    v = fs.project(np.asarray(volts))
    assert np.all(v >= 0.0) and np.all(v <= 4.0)
    for m in (A, cut):
        assert np.max(np.abs(m @ v)) <= LIMITS.max_current_ma * margin * (1 + 1e-9)
    # a feasible request comes back unchanged
    assert np.array_equal(fs.project(v), v) or np.allclose(fs.project(v), v, atol=1e-9)
