"""Coupling identification, the model-driven inverse, the loops and the error report, on the fake plant.

The fake (tests/test_control_fake.py) has the real resistor network and a known linear coupling,
optionally with a stiffening cubic term, so every expectation here is exact or independent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.optimize as so
from scipy.interpolate import RegularGridInterpolator
from test_control_fake import FakePlant, true_coupling

from metatwin.control.broyden import BroydenConfig, broyden_update, run_broyden
from metatwin.control.coupling import (
    LinearModel,
    identify_central,
    identify_lsq,
    identify_sweep,
    load_model,
    save_model,
)
from metatwin.control.evaluate import MeasuredPlant
from metatwin.control.experiment import ExperimentConfig, central_pair, flat_loss, run_experiment
from metatwin.control.feasible import FeasibleSet, feasible_set
from metatwin.control.inverse import solve_inverse
from metatwin.control.report import format_table, shape_error
from metatwin.control.targets import SHAPES, file_target, shape_target, target_summary
from metatwin.core.backend import Limits
from metatwin.core.errors import ConfigError
from metatwin.core.network import build_network
from metatwin.core.samples import Sample, get_sample

S4 = get_sample("4x4")


def fset(sample: Sample = S4) -> FeasibleSet:
    return feasible_set(Limits(), [build_network(sample).current_matrix], 0.99)


def plant_on(fake: FakePlant, target: np.ndarray | None = None) -> MeasuredPlant:
    tgt = np.zeros(fake.sample.n_nodes) if target is None else target
    return MeasuredPlant(fake, fake.measure, fset(fake.sample), tgt, fake.sample.length_mm)


def random_feasible(fs: FeasibleSet, rng: np.random.Generator, pull: float = 0.9) -> np.ndarray:
    """A strong feasible drive inside the set: random volts past the box, clipped and shrunk onto
    the current limit, then pulled towards mid-range by ``pull`` (0..1)."""
    v = fs.shrink(rng.uniform(fs.lower_v - 2.0, fs.upper_v + 2.0, fs.n_ports))
    return np.asarray(fs.centre_v + pull * (v - fs.centre_v))


# ----- coupling -------------------------------------------------------------------------------

def test_lsq_and_central_identify_a_linear_plant_exactly():
    fake = FakePlant()
    fs = fset()
    lsq = identify_lsq(plant_on(fake), fs, "4x4", rng=np.random.default_rng(0))
    central = identify_central(plant_on(fake), fs, "4x4")
    sweep = identify_sweep(plant_on(fake), fs, "4x4")
    for m in (lsq, central, sweep):
        assert np.allclose(m.c_mm_per_v, fake.c, atol=1e-9)
        v = np.linspace(0.3, 3.1, 16)
        assert np.allclose(m.predict_mm(v), fake.shape_mm(v), atol=1e-9)
    # only potential differences drive currents (C 1 = 0): rank <= P - 1; the fake's is 12
    true_rank = int(np.linalg.matrix_rank(fake.c, tol=1e-9))
    assert lsq.rank() == central.rank() == true_rank <= 15
    s = np.linalg.svd(fake.c, compute_uv=False)
    assert lsq.condition() == pytest.approx(s[0] / s[true_rank - 1], rel=1e-6)
    assert lsq.n_evaluations == 48 and central.n_evaluations == 33 and sweep.n_evaluations == 1 + 16 * 4
    assert f"rank {true_rank}" in lsq.describe()


def test_sweep_drives_one_port_at_a_time_and_over_predicts_a_stiffening_plant():
    """The paper's characterisation: each probe is the all-0 V state with one port raised (at most
    to the current limit); on a stiffening plant a drive of many ports at once moves less
    than the single-port sweeps predict."""
    fs = fset()
    stiff = FakePlant(alpha=0.1, scale_mm=2.0, gain=3.0)
    model = identify_sweep(plant_on(stiff), fs, "4x4", sweep_points=3)
    applied = stiff.applied
    assert len(applied) == 1 + 16 * 3
    assert np.all(applied[0] == fs.lower_v)
    raised = [np.flatnonzero(v > fs.lower_v) for v in applied[1:]]
    assert all(len(r) == 1 for r in raised) and [int(r[0]) for r in raised] == [j for j in range(16) for _ in range(3)]
    assert all(fs.is_feasible(v) for v in applied)  # a level past the current limit is lowered to it
    assert min(v.max() for v in applied[1:]) > 1.0 and max(v.max() for v in applied) < 4.0 + 1e-12
    stiff = FakePlant(alpha=0.1, scale_mm=2.0, gain=3.0)
    k = int(np.argmax(np.clip(stiff.c, 0.0, None).sum(axis=1)))
    v = fs.shrink(np.where(stiff.c[k] > 0, 4.0, 0.0))  # every port that lifts node k, at once
    assert model.predict_mm(v)[k] > 1.2 * stiff.shape_mm(v)[k] > 0.0
    with pytest.raises(ConfigError, match="sweep_points"):
        identify_sweep(plant_on(FakePlant()), fs, "4x4", sweep_points=0)


def test_lsq_refuses_too_few_probes():
    with pytest.raises(ConfigError, match="n_probes"):
        identify_lsq(plant_on(FakePlant()), fset(), "4x4", rng=np.random.default_rng(0), n_probes=10)


def test_model_file_round_trip_and_refusals(tmp_path):
    fake = FakePlant()
    model = identify_central(plant_on(fake), fset(), "4x4")
    path = save_model(model, tmp_path / "c.json")
    raw = json.loads(path.read_text())
    assert raw["rank"] == model.rank() and raw["sample"] == "4x4" and len(raw["c_mm_per_v"]) == 16
    back = load_model(path, "4x4")
    assert np.array_equal(back.c_mm_per_v, model.c_mm_per_v) and np.array_equal(back.v0_v, model.v0_v)
    with pytest.raises(ConfigError, match="not '8x8'"):
        load_model(path, "8x8")
    (tmp_path / "bad.json").write_text('{"sample": "4x4"}')
    with pytest.raises(ConfigError, match=r"bad\.json: not a coupling-model file"):
        load_model(tmp_path / "bad.json")


# ----- model-driven inverse -------------------------------------------------------------------

def test_inverse_with_the_true_c_reaches_every_shape_c_can_reach():
    fake = FakePlant()
    fs = fset()
    model = identify_central(plant_on(fake), fs, "4x4")
    rng = np.random.default_rng(3)
    for _ in range(5):
        v_star = random_feasible(fs, rng)
        target = fake.shape_mm(v_star)
        assert np.max(np.abs(target)) > 0.3  # a real shape, not a flat one
        res = solve_inverse(model, target, 18.0, fs)
        assert res.reachable, res.message
        assert res.max_abs_error < 5e-5  # fraction of L: < 1 um on the 4x4
        assert fs.is_feasible(res.volts)
        fake.apply(res.volts)  # and the plant indeed takes that shape
        assert np.max(np.abs(fake.shape_mm(res.volts) - target)) < 2e-4  # mm


def _reference_qp(model, target: np.ndarray, fs: FeasibleSet, length: float) -> float:
    """The same constrained least squares by an independent method (trust-constr)."""
    g = model.c_mm_per_v / length
    b = (model.u0_mm - model.c_mm_per_v @ model.v0_v - target) / length
    a = fs.current_matrix_ma_per_v
    res = so.minimize(lambda v: float(np.sum((g @ v + b) ** 2)), fs.centre_v,
                      jac=lambda v: 2 * g.T @ (g @ v + b), method="trust-constr",
                      bounds=fs.bounds(),
                      constraints=[so.LinearConstraint(a, -fs.max_current_ma, fs.max_current_ma)],
                      options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 5000})
    v = fs.shrink(res.x)
    return float(np.sum((g @ v + b) ** 2))


def test_unreachable_target_gives_the_best_feasible_answer_and_says_how_far():
    fake = FakePlant()
    fs = fset()
    model = identify_central(plant_on(fake), fs, "4x4")
    target = shape_target(S4, "dome", 0.5)  # 9 mm: far beyond what 27.5 mA can lift
    res = solve_inverse(model, target, 18.0, fs)
    assert not res.reachable
    assert "unreachable" in res.message and f"{100 * res.max_abs_error:.2f}%" in res.message
    assert fs.is_feasible(res.volts)
    at_bound = np.isclose(res.volts, 0.0) | np.isclose(res.volts, 4.0)
    assert at_bound.any() or np.max(np.abs(fs.currents_ma(res.volts))) > 0.999 * fs.max_current_ma
    ref = _reference_qp(model, target, fs, 18.0)
    assert res.loss <= ref * (1 + 1e-6) + 1e-12
    # and no random feasible point does better
    rng = np.random.default_rng(0)
    for _ in range(200):
        v = fs.shrink(rng.uniform(0, 4, 16))
        assert np.sum(((model.predict_mm(v) - target) / 18.0) ** 2) >= res.loss - 1e-12


def test_inverse_refuses_a_target_of_the_wrong_size():
    fake = FakePlant()
    model = identify_central(plant_on(fake), fset(), "4x4")
    with pytest.raises(ConfigError, match="16 node displacements"):
        solve_inverse(model, np.zeros(4), 18.0, fset())


# ----- loops ----------------------------------------------------------------------------------

def test_central_pair_stays_inside_the_box():
    x = np.array([0.0, 3.99, 2.0])
    for j in range(3):
        a, b = central_pair(x, j, 0.05, 0.0, 4.0)
        assert 0.0 <= a[j] < b[j] <= 4.0 and b[j] - a[j] == pytest.approx(0.1)


def test_experiment_loop_meets_the_stopping_rule_and_counts_every_evaluation():
    fake = FakePlant()
    fs = fset()
    target = fake.shape_mm(random_feasible(fs, np.random.default_rng(1)))
    plant = plant_on(fake, target)
    res = run_experiment(plant, fs.centre_v, ExperimentConfig())
    assert res.final.loss <= 0.005 * flat_loss(target, 18.0)
    assert res.evaluations == len(fake.applied) == plant.n_evaluations
    # each iteration: a 3-point Jacobian (2P probes) and at least one line-search point
    assert 1 <= res.iterations <= 15
    assert res.evaluations >= res.iterations * 33
    assert res.final.max_abs_error < 0.01


def strong_target(plant: FakePlant, fs: FeasibleSet, amplitude: float) -> np.ndarray:
    """A shape ``plant`` reaches under a strong drive: its response to the linear inverse of a dome."""
    lin = LinearModel("4x4", plant.c, np.zeros(16), np.zeros(16))
    return plant.shape_mm(solve_inverse(lin, shape_target(S4, "dome", amplitude), 18.0, fs).volts)


def test_model_misses_a_nonlinear_plant_the_loops_do_not():
    """Stiffening plant, model from the lsq fit: the model-driven answer misses, the loops do not."""
    fs = fset()

    def make() -> FakePlant:
        return FakePlant(alpha=0.1, scale_mm=2.0, gain=3.0)

    model = identify_lsq(plant_on(make()), fs, "4x4", rng=np.random.default_rng(2))
    target = strong_target(make(), fs, 0.2)
    assert np.max(np.abs(target)) > 2.0  # mm: well into the stiffening range
    inv = solve_inverse(model, target, 18.0, fs)
    model_err = plant_on(make(), target).evaluate(inv.volts).max_abs_error
    cfg = ExperimentConfig(stop_fraction=1e-4)
    exp = run_experiment(plant_on(make(), target), fs.centre_v, cfg)
    hyb = run_experiment(plant_on(make(), target), inv.volts, cfg, controller="hybrid")
    bro = run_broyden(plant_on(make(), target), model, inv.volts, BroydenConfig(stop_fraction=1e-4))
    assert model_err > 0.005
    for r in (exp, hyb, bro):
        assert r.final.max_abs_error < model_err / 3, (r.controller, r.final.max_abs_error, model_err)
    assert bro.evaluations <= 10 < hyb.evaluations
    # with the paper's stopping rule, the model-driven start saves most of the measurements
    paper = ExperimentConfig()
    exp_p = run_experiment(plant_on(make(), target), fs.centre_v, paper)
    hyb_p = run_experiment(plant_on(make(), target), inv.volts, paper, controller="hybrid")
    for r in (exp_p, hyb_p):
        assert r.final.loss <= 0.005 * flat_loss(target, 18.0)
    assert hyb_p.evaluations < exp_p.evaluations / 2


def test_broyden_update_satisfies_the_secant_condition_on_valid_rows():
    rng = np.random.default_rng(0)
    j = rng.normal(size=(6, 4))
    dv, du = rng.normal(size=4), rng.normal(size=6)
    rows = np.array([True, True, False, True, True, True])
    out = broyden_update(j, dv, du, rows)
    assert np.allclose((out @ dv)[rows], du[rows])
    assert np.array_equal(out[~rows], j[~rows])


def test_broyden_corrects_a_wrong_model_with_few_measurements():
    """The plant's row beams pull 40% harder and its columns 30% softer than the model's."""
    fs = fset()
    ref = FakePlant(gain=3.0)
    model = identify_central(plant_on(ref), fs, "4x4")
    plant_c = 3.0 * true_coupling(S4, row_gain=1.4, col_gain=0.7)
    target = strong_target(FakePlant(c_mm_per_v=plant_c), fs, 0.25)
    inv = solve_inverse(model, target, 18.0, fs)
    plant = plant_on(FakePlant(c_mm_per_v=plant_c), target)
    res = run_broyden(plant, model, inv.volts, BroydenConfig(stop_fraction=1e-4))
    model_err = plant.history[0].max_abs_error  # the first evaluation is the model-driven answer
    assert model_err > 0.01
    assert res.final.max_abs_error < min(0.02, model_err / 3) and res.evaluations <= 10


def test_loop_configs_refuse_bad_values():
    with pytest.raises(ConfigError, match="max_iterations"):
        ExperimentConfig(max_iterations=0)
    with pytest.raises(ConfigError, match="fd_step_v"):
        ExperimentConfig(fd_step_v=2.0)
    with pytest.raises(ConfigError, match="trust_v"):
        BroydenConfig(trust_v=0.001, min_trust_v=0.01)


# ----- targets and the error report -----------------------------------------------------------

def test_shape_library_scales_with_l_and_includes_the_papers_kinds():
    for kind in ("dome", "saddle", "tilted_plane", "two_peaks", "ripple", "peak_valley"):
        assert kind in SHAPES
    for name in SHAPES:
        t = shape_target(S4, name, 0.1)
        assert t.shape == (16,) and 0.2 < np.max(np.abs(t)) <= 1.8 + 1e-9
        assert np.allclose(shape_target(get_sample("8x8"), name, 0.1).max() / 22.4,
                           shape_target(get_sample("8x8"), name, 0.2).max() / 22.4 / 2)
    s = target_summary(shape_target(S4, "dome", 0.1), 18.0)
    assert s["f0"] == pytest.approx(flat_loss(shape_target(S4, "dome", 0.1), 18.0))
    with pytest.raises(ConfigError, match=r"target\.shape: unknown 'cube'"):
        shape_target(S4, "cube", 0.1)
    with pytest.raises(ConfigError, match="amplitude"):
        shape_target(S4, "dome", 0.9)


def test_file_targets_json_csv_and_their_errors(tmp_path):
    vals = np.linspace(-1, 1, 16)
    (tmp_path / "a.json").write_text(json.dumps({"dz_mm": vals.tolist()}))
    assert np.allclose(file_target(S4, tmp_path / "a.json"), vals)
    (tmp_path / "b.csv").write_text("node,dz_mm\n" + "".join(f"{n},{v}\n" for n, v in zip(S4.node_names, vals,
                                                                                         strict=True)))
    assert np.allclose(file_target(S4, tmp_path / "b.csv"), vals)
    (tmp_path / "c.json").write_text(json.dumps(vals[:5].tolist()))
    with pytest.raises(ConfigError, match=r"c\.json must give 16"):
        file_target(S4, tmp_path / "c.json")
    (tmp_path / "d.json").write_text(json.dumps({"n0_0": 1.0}))
    with pytest.raises(ConfigError, match="missing"):
        file_target(S4, tmp_path / "d.json")
    (tmp_path / "e.txt").write_text("1")
    with pytest.raises(ConfigError, match=r"must end in \.json or \.csv"):
        file_target(S4, tmp_path / "e.txt")


def bilinear(sample: Sample, dz: np.ndarray, n: int):
    """An independent test interpolator: bilinear over the nodes, zero on the clamped frame."""
    xs = np.concatenate([[-sample.length_mm / 2], np.unique(sample.node_xy_mm[:, 0]), [sample.length_mm / 2]])
    w = sample.sample.width_mm
    ys = np.concatenate([[-w / 2], np.unique(sample.node_xy_mm[:, 1]), [w / 2]])
    grid = np.zeros((ys.size, xs.size))
    grid[1:-1, 1:-1] = np.asarray(dz).reshape(sample.n_rows, sample.n_cols)
    f = RegularGridInterpolator((ys, xs), grid)
    x, y = np.meshgrid(np.linspace(xs[0], xs[-1], n), np.linspace(ys[0], ys[-1], n))
    return x, y, f(np.column_stack([y.ravel(), x.ravel()])).reshape(n, n)


def test_error_report_nodes_surface_and_histogram():
    target = shape_target(S4, "dome", 0.1)
    shape = target + 0.18 * np.sin(np.arange(16))  # up to 1% of L off
    valid = np.ones(16, dtype=bool)
    valid[5] = False
    rep = shape_error(S4, shape, valid, target, interp=bilinear)
    e = (shape - target) / 18.0
    assert np.isnan(rep.node_errors[5]) and rep.invalid == ("n1_1",)
    assert np.allclose(rep.node_errors[valid], e[valid])
    assert rep.max_abs_error == pytest.approx(np.max(np.abs(e[valid])))
    assert rep.rms_error == pytest.approx(np.sqrt(np.mean(e[valid] ** 2)))
    assert rep.surface_error.shape == (21, 21) and rep.surface_error.size == 441
    assert int(rep.hist_counts.sum()) == 441
    assert rep.surface_max_abs_error <= rep.max_abs_error + 1e-12  # bilinear: extremes at nodes
    summary = rep.summary()
    assert summary["invalid_nodes"] == ["n1_1"] and summary["node_errors"][5] is None
    exact = shape_error(S4, target, np.ones(16, dtype=bool), target, interp=bilinear)
    assert exact.max_abs_error == 0 and exact.surface_max_abs_error == 0


def test_table_has_the_run_summary_columns():
    row = {"controller": "model", "iterations": 1, "evaluations": 1, "max_abs_error": 0.0812,
           "rms_error": 0.03, "wall_s": 0.5}
    table = format_table([row])
    for word in ("controller", "iterations", "evaluations", "max |e|", "RMS e", "wall"):
        assert word in table
    assert "8.12" in table


def test_error_report_with_the_projects_surface_carries_the_node_errors_on_the_grid():
    """The 21 x 21 grid of the 4x4 (0.9 mm pitch) passes through the nodes (+-1.8, +-5.4 mm): there
    the surface error equals the node error, and a shape equal to its target has no error anywhere."""
    target = shape_target(S4, "saddle", 0.1)
    shape = target + 0.09 * np.cos(np.arange(16))
    rep = shape_error(S4, shape, np.ones(16, dtype=bool), target)
    assert rep.surface_error.shape == (21, 21) and int(rep.hist_counts.sum()) == 441
    on_nodes = [4, 8, 12, 16]
    for k, (x, y) in enumerate(S4.node_xy_mm):
        i = int(np.argmin(np.abs(rep.surface_x_mm[0] - x)))
        j = int(np.argmin(np.abs(rep.surface_y_mm[:, 0] - y)))
        assert i in on_nodes and j in on_nodes
        assert rep.surface_x_mm[j, i] == pytest.approx(x) and rep.surface_y_mm[j, i] == pytest.approx(y)
        assert rep.surface_error[j, i] == pytest.approx(rep.node_errors[k], abs=1e-12)
    # the clamped frame has no error
    assert np.max(np.abs(rep.surface_error[0])) < 1e-15 and np.max(np.abs(rep.surface_error[:, -1])) < 1e-15
    exact = shape_error(S4, target, np.ones(16, dtype=bool), target)
    assert exact.surface_max_abs_error == 0 and exact.hist_counts[len(exact.hist_counts) // 2] == 441
