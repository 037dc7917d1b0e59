"""Time response of the fast model: it ends on the static equilibrium, is independent of the
time step, oscillates at the eigen-frequency when undamped, and rises within the paper's 0.07 s."""

import numpy as np
import pytest

from metatwin.core.errors import ConfigError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.dynamics import Damping, first_frequency_hz, step_response
from metatwin.twin.statics.solver import Assembler, build_reduced, element_loads, solve_static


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


def _undamped_frequency_hz(red, duration_ms: float, dt_ms: float = 0.1) -> tuple[float, np.ndarray]:
    """The 1x8 beams' row 3 stepped to 1e-4 mA (the linear regime) without damping: the frequency
    (Hz) of node n3_0's oscillation from its upward zero crossings, and the beam currents."""
    s = red.sample
    cur = np.array([1e-4 if b.name.startswith("row3") else 0.0 for b in s.beams])
    r = step_response(red, np.zeros_like(cur), cur, duration_ms=duration_ms, dt_ms=dt_ms, damping=Damping(zeta=0.0))
    k = s.node_names.index("n3_0")
    x = r.node_dz_mm[:, k] - r.final_dz_mm[k]
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))  # upward zero crossings, interpolated
    assert len(up) >= 2
    t_up = r.t_ms[up] + dt_ms * (-x[up] / (x[up + 1] - x[up]))
    return 1e3 / float(np.mean(np.diff(t_up))), cur


def test_undamped_small_step_oscillates_at_the_first_eigenfrequency():
    red = build_reduced(get_sample("1x8-beams"), FieldSpec(), gravity=False)
    peak, cur = _undamped_frequency_hz(red, 200)
    q = solve_static(red, cur).q
    _, _, k0 = Assembler(red, element_loads(red, cur)).terms(q)
    assert peak == pytest.approx(first_frequency_hz(red, k0), rel=0.03)


def test_bad_damping_is_a_one_line_error():
    with pytest.raises(ConfigError, match="zeta"):
        Damping(zeta=-0.1)


# --- the corotational model (the twin's default): metatwin.twin.dynamics_corot -------------------------


@pytest.fixture(scope="module")
def four_corot(four):
    from metatwin.twin.statics.corot_solver import build_corot

    return build_corot(get_sample("4x4"), FieldSpec()), four[1]


def test_lumped_masses_hold_the_sample_mass_and_give_the_fine_mesh_first_frequency():
    """The pieces' end masses sum to the ribbon's mass (line mass x arc length); with them the flat,
    unloaded 1x8 beams' first mode equals that of the fine linear frame mesh with its own vertex
    masses (``linear_first_frequency_hz``, ds 0.1 mm; an independent assembly) within 1%, as does
    the superelements' with their Guyan mass."""
    from metatwin.twin.dynamics_corot import first_frequency_hz as corot_f1
    from metatwin.twin.dynamics_corot import lumped_mass_mg
    from metatwin.twin.statics import corot_solver
    from metatwin.twin.statics.linear_mesh import linear_first_frequency_hz
    from metatwin.twin.statics.superelement import line_mass_mg_per_mm, segment_points

    s = get_sample("1x8-beams")
    red = corot_solver.build_corot(s, FieldSpec(), gravity=False)
    m = lumped_mass_mg(red)
    arc = sum(float(np.linalg.norm(np.diff(segment_points(s, b, 0.05), axis=0), axis=1).sum())
              for b in range(len(s.beams)))
    ends = red.pieces.end_mass_mg  # (the halves at the clamps carry no dof)
    clamped = float(ends[red.dof[:, 0] < 0, 0].sum() + ends[red.dof[:, 6] < 0, 1].sum())
    assert m.sum() / 3 + clamped == pytest.approx(line_mass_mg_per_mm(s) * arc, rel=1e-9)
    heavy = lumped_mass_mg(corot_solver.build_corot(s, FieldSpec(), gravity=False,
                                                    point_masses=(("row3.0", 0.4, 0.3),)))
    assert heavy.sum() / 3 - m.sum() / 3 == pytest.approx(0.3, rel=1e-9)  # an added mass (mg) moves too
    zero = np.zeros(len(s.beams))
    asm = corot_solver.Assembler(red, corot_solver.element_loads(red, zero))
    _, _, k0 = asm.terms(np.zeros(red.n_dof))
    ref = linear_first_frequency_hz(s, ds_mm=0.1)
    assert corot_f1(asm, k0, m) == pytest.approx(ref, rel=0.01)
    sup = build_reduced(s, FieldSpec(), gravity=False)
    _, _, ks = Assembler(sup, element_loads(sup, zero)).terms(np.zeros(sup.n_dof))
    assert first_frequency_hz(sup, ks) == pytest.approx(ref, rel=0.01)


def test_corotational_step_response_ends_on_the_static_equilibrium_and_rises_within_70_ms(four_corot):
    """4x4, W0 and S0 stepped 0 -> 2 V, zeta = 0.3: the motion comes to rest on the statics'
    equilibrium (the quasi-static path from the same start) and is 90% up and within 5% inside
    the paper's 0.07 s."""
    from metatwin.twin.statics import corot_solver

    red, cur = four_corot
    r = step_response(red, np.zeros_like(cur), cur, duration_ms=150, dt_ms=0.25)
    q0 = corot_solver.solve_static(red, np.zeros_like(cur)).q
    q1 = corot_solver.solve_static(red, cur, q0).q
    static = q1[red.node_dof[:, 2]] - q0[red.node_dof[:, 2]]
    amp = float(np.abs(static).max())
    assert amp > 0.5
    assert np.abs(r.node_dz_mm[-1] - static).max() < 5e-3 * amp
    assert r.rise90_ms <= 70.0 and r.settle5_ms <= 70.0


@pytest.mark.slow  # ~9 s: two full step responses
def test_corotational_step_response_does_not_depend_on_the_time_step():
    s = get_sample("2x2-nonlinear")
    from metatwin.twin.statics.corot_solver import build_corot

    red = build_corot(s, FieldSpec())
    v = np.zeros(s.n_ports)
    v[0] = v[1] = 2.0  # W0 and W1
    cur = build_network(s).current_matrix @ v
    a = step_response(red, np.zeros_like(cur), cur, duration_ms=30, dt_ms=0.5)
    b = step_response(red, np.zeros_like(cur), cur, duration_ms=30, dt_ms=0.25)
    amp = float(np.abs(b.node_dz_mm).max())
    assert amp > 1.0
    assert np.abs(a.node_dz_mm - b.node_dz_mm[::2]).max() < 0.01 * amp


def test_corotational_undamped_small_step_oscillates_at_the_first_eigenfrequency():
    from metatwin.twin.dynamics_corot import first_frequency_hz as corot_f1
    from metatwin.twin.dynamics_corot import lumped_mass_mg
    from metatwin.twin.statics import corot_solver

    red = corot_solver.build_corot(get_sample("1x8-beams"), FieldSpec(), gravity=False)
    peak, cur = _undamped_frequency_hz(red, 100)
    asm = corot_solver.Assembler(red, corot_solver.element_loads(red, cur))
    _, _, k0 = asm.terms(corot_solver.solve_static(red, cur).q)
    assert peak == pytest.approx(corot_f1(asm, k0, lumped_mass_mg(red)), rel=0.03)
