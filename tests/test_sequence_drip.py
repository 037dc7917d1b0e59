"""The drip sequence: the Young-Laplace pendant drops, their critical volume and the frames they give."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metatwin.control.sequences import drip, generate, generator_params
from metatwin.core.errors import ConfigError
from metatwin.core.samples import get_sample

FPS = 30.0


@pytest.fixture(scope="module")
def sample():
    return get_sample("1x8-beams")


@pytest.fixture(scope="module")
def params():
    return drip.Params()


@pytest.fixture(scope="module")
def family(params):
    return drip.drop_family(params.nozzle_radius)


@pytest.fixture(scope="module")
def times(params):
    return np.arange(0.0, params.duration_s + 0.5, 1.0 / FPS)


@pytest.fixture(scope="module")
def u(sample, times, params):
    return drip.frames(sample, times, params)


# ----- the Young-Laplace profile -----------------------------------------------------------------------

@pytest.mark.parametrize("crossing", [0, 1])
def test_small_drop_is_a_sphere_of_the_apex_radius(crossing):
    """Bond number b^2 = 1e-8: gravity is negligible, the profile is the sphere x^2 + (z - b)^2 = b^2."""
    b, r_n = 1e-4, 0.6e-4
    prof = drip.pendant_profile(b, r_n, crossing=crossing)
    assert np.max(np.abs(prof.x**2 + (prof.z - b) ** 2 - b**2)) / b**2 < 1e-6
    assert prof.x[-1] == pytest.approx(r_n, rel=1e-9)
    # the spherical cap below the rim: less than a hemisphere on the way out, more on the return
    h = b - math.sqrt(b**2 - r_n**2) if crossing == 0 else b + math.sqrt(b**2 - r_n**2)
    assert prof.height == pytest.approx(h, rel=1e-6)
    assert prof.volume == pytest.approx(math.pi * h**2 * (3.0 * b - h) / 3.0, rel=1e-6)


def test_gravity_departs_from_the_sphere_as_the_bond_number():
    dev = []
    for b in (1e-2, 1e-3):
        prof = drip.pendant_profile(b, 0.6 * b, crossing=1)
        dev.append(np.max(np.abs(prof.x**2 + (prof.z - b) ** 2 - b**2)) / b**2)
    assert dev[0] / dev[1] == pytest.approx(100.0, rel=0.02)


def test_family_members_balance_weight_against_surface_tension_and_pressure(family):
    r_n = family.nozzle_radius
    force = 2.0 * math.pi * r_n * np.sin(family.contact_angle) - math.pi * r_n**2 * (
        2.0 * family.apex_curvature - family.height)
    assert np.allclose(force[1:], family.volume[1:], rtol=1e-5, atol=1e-7)


def test_the_family_volume_has_an_interior_maximum(family):
    c = family.critical
    assert 0 < c < len(family.volume) - 1
    assert np.all(np.diff(family.volume[: c + 1]) > 0.0)
    assert np.all(family.volume[c + 1:] < family.critical_volume)
    # r_n = 0.5 a: V_c, H_c, b_c of the pendant drop at its limit of stability
    assert family.critical_volume == pytest.approx(2.3859, abs=2e-4)
    assert family.critical_height == pytest.approx(2.1541, abs=2e-3)
    assert family.critical_apex_radius == pytest.approx(0.6521, abs=1e-3)
    assert family.neck_radius[family.critical] < family.nozzle_radius


def test_neck_law_matches_day_hinch_lister():
    # water: the critical neck (0.488 a, a = 2.7 mm) collapses in about 10 ms
    h0 = 0.488 * 2.7e-3
    tau0 = math.sqrt(1000.0 * h0**3 / (0.7**3 * 0.072))
    assert float(drip.neck_radius_m(tau0, 0.072, 1000.0)) == pytest.approx(h0, rel=1e-12)
    assert 5e-3 < tau0 < 15e-3
    ratio = drip.neck_radius_m(np.array([tau0 / 8.0]), 0.072, 1000.0)[0] / h0
    assert ratio == pytest.approx(0.25, rel=1e-12)


# ----- the sequence ------------------------------------------------------------------------------------

def test_growth_stops_at_the_critical_volume(sample, params, family):
    t_grow = params.grow_fraction * params.duration_s
    t = np.linspace(0.0, params.duration_s, 301)
    v = drip.growth_volume(t, params)
    assert v[0] == 0.0
    assert np.all(np.diff(v) >= 0.0)
    assert np.max(v) == pytest.approx(family.critical_volume, rel=1e-12)
    assert np.all(v[t >= t_grow] == pytest.approx(family.critical_volume, rel=1e-12))
    assert np.all(v[t < t_grow] < family.critical_volume)
    at_end = drip.frames(sample, np.array([t_grow]), params)[0]
    assert np.allclose(at_end, drip.static_frame(sample, family.critical_volume, params), atol=1e-9)


def test_frames_shape_and_bounds(u, times, sample, params):
    assert u.shape == (len(times), sample.n_nodes) == (len(times), 8)
    assert np.all(np.isfinite(u))
    assert np.all(u <= 0.0)
    assert np.max(np.abs(u)) <= params.depth_mm + 1e-9
    assert np.max(np.abs(u)) > 0.9 * params.depth_mm


def test_frames_symmetric_about_the_nozzle_and_deepest_in_the_middle(u, sample):
    y = sample.node_xy_mm[:, 1]
    mirror = np.argsort(-y)
    assert np.allclose(y[mirror], -y)
    assert np.allclose(u, u[:, mirror], atol=1e-12)
    wet = np.min(u, axis=1) < -1e-6
    middle = np.argsort(np.abs(y))[:2]
    assert np.all(np.isin(np.argmin(u[wet], axis=1), middle))


def test_nodes_outside_the_drop_stay_on_the_ceiling(u, times, sample, params, family):
    # while the drop is a cap it spans the nozzle: r_n on the lateral scale of the sequence
    scale_y = params.span_mm / 2.0 / np.max(family.half_width[: family.critical + 1])
    cap_mm = family.nozzle_radius * scale_y
    r = np.abs(sample.node_xy_mm[:, 1])
    early = (times > 0.0) & (times < 0.2 * params.grow_fraction * params.duration_s)
    assert np.any(r > cap_mm) and np.any(r < cap_mm)
    assert np.all(u[early][:, r > cap_mm] == 0.0)
    assert np.all(u[early][:, r < cap_mm] < 0.0)


def test_depth_grows_monotonically_while_the_drop_grows(u, times, params):
    grow = times <= params.grow_fraction * params.duration_s
    assert np.all(np.diff(u[grow], axis=0) <= 1e-12)
    assert np.all(u[0] == 0.0)


def test_pinch_off_lowers_the_bulb_then_leaves_the_residue(sample, u, times, params, family):
    t_grow = params.grow_fraction * params.duration_s
    t_break = t_grow + params.break_fraction * (params.duration_s - t_grow)
    pinch = (times >= t_grow) & (times <= t_break)
    assert np.all(np.diff(u[pinch], axis=0) <= 1e-12)
    residue = drip.static_frame(sample, params.residue_fraction * family.critical_volume, params)
    assert np.all(residue[np.argsort(np.abs(sample.node_xy_mm[:, 1]))[:2]] < 0.0)
    after = times >= params.duration_s
    assert np.allclose(u[after], residue, atol=1e-12)
    last = np.argmin(np.abs(times - (params.duration_s - 1.0 / FPS)))
    assert np.max(np.abs(u[last] - residue)) < 0.05


def test_frame_to_frame_change_is_bounded_at_30_fps(u):
    assert np.max(np.abs(np.diff(u, axis=0))) < 0.5


def test_times_outside_the_sequence(sample, params):
    u = drip.frames(sample, np.array([-1.0, 0.0, params.duration_s, params.duration_s + 10.0]), params)
    assert np.all(u[:2] == 0.0)
    assert np.allclose(u[2], u[3], atol=1e-12)


def test_generate_runs_the_drip_generator(sample, params):
    t = np.linspace(0.0, params.duration_s, 7)
    assert np.allclose(generate("drip", sample, t, params), drip.frames(sample, t, params))


# ----- parameters --------------------------------------------------------------------------------------

def test_params_from_a_table():
    p = generator_params("drip", {"depth_mm": 2.5, "duration_s": 6}, "x.toml")
    assert isinstance(p, drip.Params)
    assert p.depth_mm == 2.5 and p.duration_s == 6.0
    assert p.nozzle_radius == pytest.approx(0.5)


@pytest.mark.parametrize("table, key", [
    ({"depth_mm": -1.0}, "depth_mm"),
    ({"depth_mm": 0.0}, "depth_mm"),
    ({"nozzle_radius_mm": 0.0}, "nozzle_radius_mm"),
    ({"nozzle_radius_mm": 5.0}, "nozzle_radius_mm"),
    ({"capillary_length_mm": -2.7}, "capillary_length_mm"),
    ({"grow_fraction": 1.0}, "grow_fraction"),
    ({"grow_fraction": 0.0}, "grow_fraction"),
    ({"break_fraction": 1.5}, "break_fraction"),
    ({"residue_fraction": 0.0}, "residue_fraction"),
    ({"stretch_fraction": -0.1}, "stretch_fraction"),
    ({"edge_mm": 12.0}, "edge_mm"),
    ({"duration_s": "long"}, "duration_s"),
    ({"nozzle_mm": 1.0}, "nozzle_mm"),
])
def test_bad_params_are_refused(table, key):
    with pytest.raises(ConfigError) as err:
        generator_params("drip", table, "x.toml")
    message = str(err.value)
    assert f"sequence.params.{key}" in message
    assert message.startswith("x.toml")
    assert "\n" not in message
