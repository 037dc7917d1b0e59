"""The dynamics-aware lag compensation: the modal response, the pre-shaped schedule, the twin."""

from __future__ import annotations

import numpy as np
import pytest

from metatwin.control.coupling import LinearModel
from metatwin.control.feasible import feasible_set
from metatwin.control.sequences.lag import compensate_lag
from metatwin.control.sequences.response import ModalResponse, ModalState
from metatwin.core.backend import Limits
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample

FPS = 30.0


def _device(seed: int = 0) -> tuple[LinearModel, ModalResponse, object, float]:
    """A linear device of the 2x2 sample's size: a coupling model and four lightly damped modes
    (20-45 Hz, zeta 0.2: slower than a 30 fps frame), and its feasible set."""
    s = get_sample("2x2-nonlinear")
    rng = np.random.default_rng(seed)
    c = rng.normal(0.0, 0.3, (s.n_nodes, s.n_ports))
    c -= c.mean(axis=1, keepdims=True)  # only potential differences drive currents
    model = LinearModel(s.name, c, np.zeros(s.n_ports), np.zeros(s.n_nodes), "test")
    shapes = np.linalg.qr(rng.normal(size=(s.n_nodes, s.n_nodes)))[0] * 0.5
    w = 2 * np.pi * np.array([20.0, 28.0, 36.0, 45.0]) * 1e-3
    resp = ModalResponse(shapes, w, np.full(4, 0.2), np.linalg.pinv(shapes), np.zeros((4, s.n_ports)))
    fs = feasible_set(Limits(), [build_network(s).current_matrix])
    return model, resp, fs, s.length_mm


def _played(model: LinearModel, resp: ModalResponse, volts: np.ndarray) -> np.ndarray:
    """(T, K) the device's node heights at each capture (one period after each switch)."""
    state = resp.rest()
    out = []
    for v in volts:
        static = model.predict_mm(v)
        state = resp.advance(state, static, v, 1e3 / FPS)
        out.append(resp.shape_mm(state, static, v))
    return np.array(out)


def test_the_modes_move_as_damped_oscillators_towards_the_static_shape():
    model, resp, _, _ = _device()
    v = np.full(model.n_ports, 0.0)
    v[0] = 1.0
    static = model.predict_mm(v)
    state, seen = resp.rest(), []
    for _ in range(400):
        state = resp.advance(state, static, v, 1.0)
        seen.append(resp.shape_mm(state, static, v))
    seen = np.array(seen)
    mode = resp.from_shape @ static  # each mode's share, an oscillator's step response
    w, z = resp.omega_rad_ms, resp.zeta
    wd = w * np.sqrt(1 - z**2)
    t = np.arange(1, 401)[:, None]
    ref = mode * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z * w / wd * np.sin(wd * t)))
    assert np.allclose(seen, ref @ resp.node_shapes_mm.T, atol=1e-9)
    import scipy.linalg as sla

    t11, t12, t21, t22 = resp.transition(33.3)  # the closed form is the matrix exponential
    for i, (wi, zi) in enumerate(zip(w, z, strict=True)):
        m = sla.expm(np.array([[0.0, 1.0], [-wi**2, -2 * zi * wi]]) * 33.3)
        assert np.allclose(m.ravel(), [t11[i], t12[i], t21[i], t22[i]], atol=1e-12)
    assert np.abs(seen[-1] - static).max() < 1e-4 * np.abs(static).max()
    assert resp.shape_mm(ModalState(mode, np.zeros(4)), static, v) == pytest.approx(static)


def test_the_pre_shaped_schedule_meets_the_plan_at_each_capture():
    """On a device that rings slower than the frame rate, the static plan played as it is misses
    its shapes at the captures by a large fraction of their change; the pre-shaped schedule meets
    them, stays in the feasible set, and comes back to the static volts where the plan holds."""
    model, resp, fs, length = _device()
    t = np.arange(30) / FPS
    centre = fs.centre_v
    swing = np.zeros(model.n_ports)
    swing[[0, 3]] = 0.8, -0.8
    ramp = np.clip(t / 0.4, 0.0, 1.0)
    plan_v = centre + np.outer(ramp * (1 - ramp) * 4 * np.sin(2 * np.pi * 1.5 * t), swing)
    plan_v[20:] = plan_v[19]  # then it holds
    goal = np.array([model.predict_mm(v) for v in plan_v])
    comp = compensate_lag(plan_v, model, resp, FPS, fs, length, smooth_v_weight=0.0, lookahead=0.0)
    plain_err = np.abs(_played(model, resp, plan_v) - goal).max()
    comp_err = np.abs(_played(model, resp, comp.volts) - goal).max()
    assert np.allclose(_played(model, resp, comp.volts), comp.predicted_mm, atol=1e-9)  # its own prediction
    assert np.allclose(_played(model, resp, plan_v), comp.uncompensated_mm, atol=1e-9)
    assert plain_err > 0.2 * np.abs(np.diff(goal, axis=0)).max() and comp_err < 0.01 * plain_err
    assert all(fs.is_feasible(v) for v in comp.volts)
    assert np.abs(comp.volts[-1] - plan_v[-1]).max() < 1e-3  # a held frame plays its static volts
    # the lookahead and smoothing terms trade a little of the capture error for calmer volts
    calm = compensate_lag(plan_v, model, resp, FPS, fs, length, smooth_v_weight=1e-6, lookahead=0.5)
    jumps = [float(np.abs(np.diff(v, axis=0)).sum()) for v in (comp.volts, calm.volts)]
    assert jumps[1] < jumps[0]
    assert np.abs(_played(model, resp, calm.volts) - goal).max() < 0.5 * plain_err


def test_the_pre_shaped_schedule_never_leaves_the_feasible_set():
    """A plan that asks for more than the limits give: every command stays feasible."""
    model, resp, fs, length = _device(seed=3)
    t = np.arange(12) / FPS
    plan_v = np.clip(fs.centre_v + np.outer(np.sign(np.sin(2 * np.pi * 4 * t)), np.linspace(-2, 2, 8)), 0, 4)
    plan_v = np.array([fs.project(v) for v in plan_v])
    comp = compensate_lag(plan_v, model, resp, FPS, fs, length, smooth_v_weight=1e-4)
    assert all(fs.is_feasible(v) for v in comp.volts)


@pytest.mark.slow  # ~1-2 min: 67 ms of the 4x4's motion
def test_the_modes_predict_the_4x4_s_motion_after_a_step():
    """A step between two random drives of the 4x4 (0.4 mm at the node that moves most): at the
    capture one 30 fps frame later the twin's own integrator is 27% of the step off its static
    shape, the modes' prediction 7%; the validation trusts them."""
    from metatwin.control.sequences.response import fit_response, twin_response
    from metatwin.twin.backend import open_twin

    s = get_sample("4x4")
    rng = np.random.default_rng(1)
    v1 = rng.uniform(0, 1.0, s.n_ports)
    v2 = np.clip(v1 + rng.uniform(-0.3, 0.3, s.n_ports), 0, 4)
    with open_twin(s) as twin:
        resp = twin_response(twin)
        assert 19 < resp.f_hz[0] < 21 and 0.15 < resp.zeta[0] < 0.2
        twin.apply(v1)
        start = twin.static_dz_mm()
        twin.apply_timed(v2)
        final = twin.static_dz_mm()
        step = float(np.abs(final - start).max())
        state = ModalState(resp.static_amplitude(start, v1), np.zeros(resp.n_modes))
        twin.advance(1e3 / FPS)
        state = resp.advance(state, final, v2, 1e3 / FPS)
        x = twin.node_dz_mm()
        model_err = float(np.abs(x - resp.shape_mm(state, final, v2)).max()) / step
        static_err = float(np.abs(x - final).max()) / step
        print(f"step {step:.3f} mm: static {100 * static_err:.1f}%, modes {100 * model_err:.1f}% of the step")
        assert static_err > 0.2 and model_err < 0.1
        assert fit_response(twin, resp, v1, v2, 1e3 / FPS)[1].trusted
