import dataclasses

import numpy as np
import pytest

from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec, field_at
from metatwin.twin.actuation.lorentz import edge_forces_mn
from metatwin.twin.statics.frame import Section, chain_stiffness
from metatwin.twin.statics.solver import build_reduced, solve_static
from metatwin.twin.statics.superelement import condense


def test_lorentz_sign_flips_with_current_and_field_and_vanishes_parallel():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = np.array([0.0, 0.224, 0.0])
    f = edge_forces_mn(pts, 10.0, b)[0]
    assert f[2] == pytest.approx(10.0 * 1.0 * 0.224 * 1e-3)  # mA * mm * T -> mN
    assert np.allclose(edge_forces_mn(pts, -10.0, b)[0], -f)
    assert np.allclose(edge_forces_mn(pts, 10.0, -b)[0], -f)
    assert np.allclose(edge_forces_mn(pts, 10.0, np.array([0.3, 0.0, 0.0]))[0], 0.0)


def test_clamped_straight_rod_matches_euler_bernoulli():
    """Uniform load on a clamped-clamped PI ribbon: mid deflection q L^4 / (384 E I) within 2%."""
    s = get_sample("4x4")
    sec = Section(s.pi.young_gpa * 1e6, 1e6, s.pi.width_um * 1e-3, s.pi.thickness_um * 1e-3)
    length, n = 3.6, 72
    pts = np.c_[np.linspace(0, length, n + 1), np.zeros(n + 1), np.zeros(n + 1)]
    q = 1e-5  # mN/mm
    f = np.zeros((n + 1, 3))
    f[:, 2] = q * length / n
    f[[0, -1], 2] *= 0.5
    half = condense(sec, pts, f, np.zeros_like(f), np.ones(n + 1), 0)
    mid = half.recover_per_ma.reshape(-1, 3)[n // 2 - 1, 2]  # interior point n/2 (clamped ends)
    exact = q * length**4 / (384 * sec.young_kpa * sec.i_out)
    assert mid == pytest.approx(exact, rel=0.02)


def test_frame_cantilever_tip_load():
    sec = Section(2.5e6, 1e6, 0.16, 0.0075)
    n, length = 20, 3.6
    pts = np.c_[np.linspace(0, length, n + 1), np.zeros(n + 1), np.zeros(n + 1)]
    k = chain_stiffness(sec, pts)
    free = np.arange(6, 6 * (n + 1))
    f = np.zeros(6 * (n + 1))
    f[-4] = 1e-4
    u = np.linalg.solve(k[np.ix_(free, free)], f[free])
    assert u[-4] == pytest.approx(1e-4 * length**3 / (3 * 2.5e6 * sec.i_out), rel=1e-9)


def _response(sample, fld, volts, gravity=False, ds=0.05):
    red = build_reduced(sample, fld, gravity=gravity, ds_mm=ds)
    i = build_network(sample).current_matrix @ volts
    return solve_static(red, i).q[red.node_dof[:, 2]]


SMALL = 0.01 * np.array([0.3, 0.0, 0.1, 0.0, 0.0, 0.2, 0.0, 0.1, 0.2, 0.0, 0.0, 0.1, 0.0, 0.1, 0.3, 0.0])


def test_scaling_law_small_signal():
    """Small-signal node response scales with B, 1/E_PI and 1/h_PI^3 (paper's C scaling)."""
    s = get_sample("4x4")
    base = _response(s, FieldSpec(), SMALL)
    k = int(np.argmax(np.abs(base)))
    b2 = _response(s, FieldSpec(tesla=0.448), SMALL)
    e2 = _response(dataclasses.replace(s, pi=dataclasses.replace(s.pi, young_gpa=5.0)), FieldSpec(), SMALL)
    h2 = _response(dataclasses.replace(s, pi=dataclasses.replace(s.pi, thickness_um=9.0)), FieldSpec(), SMALL)
    assert b2[k] / base[k] == pytest.approx(2.0, rel=0.05)
    assert e2[k] / base[k] == pytest.approx(0.5, rel=0.05)
    assert h2[k] / base[k] == pytest.approx((7.5 / 9.0) ** 3, rel=0.05)


def test_mesh_refinement_changes_result_little():
    s = get_sample("4x4")
    v = SMALL * 800
    coarse = _response(s, FieldSpec(), v, gravity=True, ds=0.05)
    fine = _response(s, FieldSpec(), v, gravity=True, ds=0.025)
    assert np.abs(coarse - fine).max() < 0.02 * np.abs(fine).max()


def test_one_equilibrium_from_flat_or_warm():
    s = get_sample("4x4")
    red = build_reduced(s, FieldSpec())
    net = build_network(s)
    rng = np.random.default_rng(4)
    v1, v2 = rng.uniform(0, 2.5, 16), rng.uniform(0, 2.5, 16)
    flat = solve_static(red, net.current_matrix @ v2)
    warm = solve_static(red, net.current_matrix @ v2, solve_static(red, net.current_matrix @ v1).q)
    z_flat, z_warm = flat.q[red.node_dof[:, 2]], warm.q[red.node_dof[:, 2]]
    assert np.abs(z_flat - z_warm).max() < 1e-6 * max(1.0, np.abs(z_flat).max())


def test_magnet_field_centre_and_shift():
    centred = FieldSpec(model="magnet")
    b0 = field_at(centred, np.zeros((1, 3)))[0]
    assert np.linalg.norm(b0) == pytest.approx(0.224, rel=1e-6)
    assert np.degrees(np.arctan2(b0[1], b0[0])) == pytest.approx(45.0, abs=1e-6)
    shifted = FieldSpec(model="magnet", dx_mm=8, dy_mm=12, dtheta_deg=15)
    b1 = field_at(shifted, np.zeros((1, 3)))[0]
    assert abs(np.linalg.norm(b1) - 0.224) > 0.01  # a displaced sample sees another field


@pytest.mark.slow  # ~11 s: a linear fit on 30 random drives and a response curve
def test_the_2x2_nonlinear_sample_stiffens_and_defeats_a_linear_fit():
    """The linearity check, on the default (corotational) model: u = C V fitted on random
    drives leaves a clearly larger error on the 2x2 than on the 4x4 (2.0% of L, slow test below);
    the 2x2's response to one drive direction stiffens ~3x over the range."""
    from validation.fidelity import linearity, response_curve

    lin = linearity("2x2-nonlinear", n_fit=20, n_test=10, piece_mm=0.7)
    assert lin["unsettled_drives"] == 0 and lin["max_abs_u_over_l"] > 0.2
    assert lin["max_abs_error"] > 0.04  # 40 + 20 drives: 6.6%
    curve = response_curve("2x2-nonlinear", scales=(0.05, 0.9))
    assert curve[0]["u_per_scale_mm"] > 2.5 * curve[1]["u_per_scale_mm"]
    assert curve[1]["max_current_ma"] < 27.5


@pytest.mark.slow
def test_the_4x4_is_nearly_linear_over_the_papers_range_and_the_2x2_is_not():
    from validation.fidelity import linearity

    four = linearity("4x4", n_fit=40, n_test=20, piece_mm=0.7)
    two = linearity("2x2-nonlinear", n_fit=40, n_test=20, piece_mm=0.7)
    assert four["max_abs_u_over_l"] > 0.2 and four["max_abs_error"] < 0.03  # "a few % of L": 2.0%
    assert two["max_abs_error"] > 2 * four["max_abs_error"]
