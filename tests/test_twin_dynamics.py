"""Time response of the fast model: it ends on the static equilibrium, is independent of the
time step, oscillates at the eigen-frequency when undamped, and rises within the paper's 0.07 s."""

import numpy as np
import pytest

from control.errors import ConfigError
from twin.actuation.field import FieldSpec
from twin.actuation.network import build_network
from twin.dynamics import Damping, first_frequency_hz, step_response
from twin.samples import get_sample
from twin.statics.solver import Assembler, build_reduced, element_loads, solve_static


@pytest.fixture(scope="module")
def four():
    s = get_sample("4x4")
    red = build_reduced(s, FieldSpec())
    net = build_network(s)
    v = np.zeros(s.n_ports)
    v[0] = v[s.n_ports // 2] = 2.0  # W0 and S0 at 2 V
    return red, net.current_matrix @ v


def test_step_response_ends_on_the_static_equilibrium_and_rises_within_70_ms(four):
    red, cur = four
    r = step_response(red, np.zeros_like(cur), cur, duration_ms=150, dt_ms=0.5)
    j = int(np.argmax(np.abs(r.final_dz_mm)))
    assert abs(r.final_dz_mm[j]) > 0.2
    assert r.node_dz_mm[-1] == pytest.approx(r.final_dz_mm, abs=5e-3 * abs(r.final_dz_mm[j]))
    assert r.rise90_ms <= 70.0
    assert r.settle5_ms <= 70.0


def test_step_response_does_not_depend_on_the_time_step(four):
    red, cur = four
    a = step_response(red, np.zeros_like(cur), cur, duration_ms=60, dt_ms=0.5)
    b = step_response(red, np.zeros_like(cur), cur, duration_ms=60, dt_ms=0.25)
    amp = float(np.abs(a.final_dz_mm).max())
    assert np.abs(a.node_dz_mm - b.node_dz_mm[::2]).max() < 0.01 * amp


def test_undamped_small_step_oscillates_at_the_first_eigenfrequency():
    s = get_sample("1x8-beams")
    red = build_reduced(s, FieldSpec(), gravity=False)
    cur = np.array([1e-4 if b.name.startswith("row3") else 0.0 for b in s.beams])  # linear regime
    r = step_response(red, np.zeros_like(cur), cur, duration_ms=200, dt_ms=0.1, damping=Damping(zeta=0.0))
    k = s.node_names.index("n3_0")
    x = r.node_dz_mm[:, k] - r.final_dz_mm[k]
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))  # upward zero crossings, interpolated
    t_up = r.t_ms[up] + 0.1 * (-x[up] / (x[up + 1] - x[up]))
    peak = 1e3 / float(np.mean(np.diff(t_up)))  # Hz
    q = solve_static(red, cur).q
    _, _, k0 = Assembler(red, element_loads(red, cur)).terms(q)
    assert peak == pytest.approx(first_frequency_hz(red, k0), rel=0.03)


def test_bad_damping_is_a_one_line_error():
    with pytest.raises(ConfigError, match="zeta"):
        Damping(zeta=-0.1)
