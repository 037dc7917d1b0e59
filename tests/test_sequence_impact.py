"""The drop-impact sequence (paper Fig. 2b, c) against the published laws it follows.

beta_max = 0.9 We^(1/4) (Clanet et al. 2004), the time of beta_max, Rayleigh's l = 2 frequency and
the decay rate are all measured from the generated beta(t) and compared with the formulas written
out here from the physical parameters, independently of the module.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from metatwin.control.sequences import generate, generator_params
from metatwin.control.sequences.impact import Params, characteristics, frames, spreading_ratio, surface
from metatwin.core.errors import ConfigError
from metatwin.core.samples import get_sample

P = Params()
FPS = 30.0


def weber(p: Params) -> float:
    return p.rho_kg_m3 * p.speed_m_s**2 * (p.diameter_mm * 1e-3) / p.sigma_n_m


def rayleigh_omega2(p: Params) -> float:
    """Rayleigh (1879): omega_l^2 = l (l - 1)(l + 2) sigma / (rho R^3), l = 2, R = D0 / 2 (rad/s)."""
    radius = 0.5 * p.diameter_mm * 1e-3
    return math.sqrt(2 * 1 * 4 * p.sigma_n_m / (p.rho_kg_m3 * radius**3))


def extrema(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times and values of the local extrema of a densely sampled y(t) (parabolic refinement)."""
    i = np.where(np.diff(np.sign(np.diff(y))) != 0)[0] + 1
    y0, y1, y2 = y[i - 1], y[i], y[i + 1]
    den = y0 - 2 * y1 + y2
    shift = np.where(den != 0, 0.5 * (y0 - y2) / np.where(den != 0, den, 1.0), 0.0)
    dt = t[1] - t[0]
    return t[i] + shift * dt, y1 - 0.25 * (y0 - y2) * shift


@pytest.mark.parametrize("kw", [{}, {"speed_m_s": 2.0, "diameter_mm": 3.0}, {"speed_m_s": 0.6, "diameter_mm": 1.5}])
def test_beta_max_is_clanet_law_and_comes_at_t_max(kw):
    p = Params(**kw)
    d0, u = p.diameter_mm * 1e-3, p.speed_m_s
    t_contact = d0 / u * p.time_scale  # the fall lasts one diameter at U
    t_max = t_contact + p.spread_time_ratio * d0 / u * p.time_scale
    t = np.linspace(0.0, t_max + 5 * (t_max - t_contact), 200001)
    beta = spreading_ratio(t, p)
    assert beta.max() == pytest.approx(0.9 * weber(p) ** 0.25, rel=1e-9)
    assert spreading_ratio(np.array([t_max]), p)[0] == pytest.approx(0.9 * weber(p) ** 0.25, rel=1e-12)
    assert t[np.argmax(beta)] == pytest.approx(t_max, abs=2 * (t[1] - t[0]))
    # falling at beta = 1, then a monotone rise to beta_max
    np.testing.assert_allclose(beta[t <= t_contact], 1.0)
    rise = beta[(t >= t_contact) & (t <= t_max)]
    assert np.all(np.diff(rise) >= -1e-12)
    c = characteristics(p)
    assert c["weber"] == pytest.approx(weber(p)) and c["beta_max_s"] == pytest.approx(t_max)


def test_default_numbers():
    c = characteristics(P)
    assert c["weber"] == pytest.approx(1000 * 1.0**2 * 2e-3 / 0.072)  # 27.8
    assert c["beta_max"] == pytest.approx(2.066, abs=1e-3)
    assert c["f2_hz"] == pytest.approx(120.79, abs=0.01)
    assert c["impact_number"] < 1.0
    # the equilibrium cap holds the drop's volume: pi h (3 a^2 + h^2) / 6 = pi D0^3 / 6
    th = math.radians(P.contact_angle_deg)
    a = 0.5 * c["beta_eq"] * P.diameter_mm
    h = a * (1 - math.cos(th)) / math.sin(th)
    assert math.pi * h * (3 * a**2 + h**2) / 6 == pytest.approx(math.pi * P.diameter_mm**3 / 6)
    assert c["f2_sequence_hz"] < 2.0 and c["duration_s"] == pytest.approx(P.duration_s)


@pytest.mark.parametrize("kw", [{}, {"speed_m_s": 2.0, "diameter_mm": 3.0, "damping_ratio": 0.1}])
def test_oscillation_runs_at_rayleigh_frequency_and_decays_at_the_stated_rate(kw):
    p = Params(**kw)
    c = characteristics(p)
    t = np.linspace(c["beta_max_s"], c["duration_s"], 400001)
    beta = spreading_ratio(t, p)
    dev = beta - c["beta_eq"]
    # zero crossings of beta - beta_eq are half a period apart
    i = np.where(np.sign(dev[:-1]) != np.sign(dev[1:]))[0]
    cross = t[i] - dev[i] * (t[i + 1] - t[i]) / (dev[i + 1] - dev[i])
    assert cross.size >= 4
    f_measured = 1.0 / (2.0 * np.mean(np.diff(cross)))
    f_rayleigh = rayleigh_omega2(p) / (2 * math.pi) / p.time_scale
    assert f_measured == pytest.approx(f_rayleigh, rel=1e-4)
    # successive extremes of beta - beta_eq shrink by exp(-gamma pi / omega_2), gamma = zeta omega_2
    te, ye = extrema(t, dev)
    ratio = np.abs(ye[1:] / ye[:-1])
    np.testing.assert_allclose(ratio[:3], math.exp(-p.damping_ratio * math.pi), rtol=1e-3)
    np.testing.assert_allclose(np.diff(te[:4]), 0.5 / f_rayleigh, rtol=1e-3)
    # the recoil: beta falls past beta_eq (the drop gathers back, narrower and taller)
    assert beta.min() < c["beta_eq"] - 0.2 * (c["beta_max"] - c["beta_eq"])


def test_lamb_damping_option():
    p = Params(damping="lamb")
    radius = 0.5 * p.diameter_mm * 1e-3
    lamb = (2 - 1) * (2 * 2 + 1) * p.nu_m2_s / radius**2  # Lamb: (l - 1)(2l + 1) nu / R^2 = 5 1/s
    c = characteristics(p)
    assert c["decay_rate_1_s"] == pytest.approx(lamb)
    omega = rayleigh_omega2(p) / p.time_scale
    t = np.linspace(c["beta_max_s"], c["beta_max_s"] + 40 * math.pi / omega, 200001)
    te, ye = extrema(t, spreading_ratio(t, p) - c["beta_eq"])
    gamma = -np.polyfit(te, np.log(np.abs(ye)), 1)[0] * p.time_scale
    assert gamma == pytest.approx(lamb, rel=1e-3)
    assert c["duration_s"] > 100.0  # hundreds of periods at Lamb's rate


def test_decays_to_rest_and_holds():
    c = characteristics(P)
    end = c["duration_s"]
    beta_end = spreading_ratio(np.array([end, end + 30.0]), P)
    tol = P.settle_fraction * (c["beta_max"] - c["beta_eq"]) * 1.1
    assert abs(beta_end[0] - c["beta_eq"]) < tol and beta_end[1] == beta_end[0]
    for name in ("4x4", "8x8"):
        sample = get_sample(name)
        length = sample.sample.length_mm
        u = frames(sample, np.arange(end - 1.0, end + 2.0, 1 / FPS), P)
        assert np.abs(u - u[-1]).max() < 0.002 * length
        np.testing.assert_array_equal(u[-1], frames(sample, np.array([end + 100.0]), P)[0])
        assert u[-1].max() > 0.02 * length  # the cap at rest is there


def test_volume_is_conserved_after_contact():
    c = characteristics(P)
    r = np.linspace(0.0, 1.0, 20001)
    t = np.linspace(c["contact_s"], c["duration_s"], 60)
    h = surface(r, t, P)
    vol = np.trapezoid(h * 2 * np.pi * r, r, axis=1)
    np.testing.assert_allclose(vol, vol[0], rtol=1e-5)
    # while falling the drop's volume on the wall ramps in from nothing
    fall = np.trapezoid(surface(r, np.linspace(0.0, c["contact_s"], 7), P) * 2 * np.pi * r, r, axis=1)
    assert fall[0] == 0.0 and np.all(np.diff(fall) > 0) and fall[-1] == pytest.approx(vol[0], rel=1e-5)


def test_the_rim_moves_out_and_back():
    c = characteristics(P)
    r = np.linspace(0.0, 1.0, 2001)

    def edge(t: float) -> float:
        """Outer radius (2 r / L) where the surface falls below 1 % of its peak."""
        h = surface(r, np.array([t]), P)[0]
        return float(r[np.nonzero(h > 0.01 * h.max())[0][-1]])

    def crest(t: float) -> float:
        h = surface(r, np.array([t]), P)[0]
        return float(r[np.argmax(h)])

    contact, tmax = c["contact_s"], c["beta_max_s"]
    recoil = tmax + 0.5 / c["f2_sequence_hz"]
    assert edge(contact) < edge(0.5 * (contact + tmax)) < edge(tmax)
    rest = c["duration_s"]
    assert edge(recoil) < edge(rest) < edge(tmax)  # the recoil gathers the drop past its rest cap
    centre = surface(np.zeros(1), np.array([contact, tmax, recoil, rest]), P)[:, 0]
    assert centre[2] > centre[3] > centre[1]
    assert max(centre[0], centre[2]) == pytest.approx(P.amplitude_l, rel=1e-6)  # the tallest moment
    assert crest(contact) == 0.0 and crest(tmax) > 0.8 * P.span_l  # the rim at the lamella's edge
    assert crest(recoil) == 0.0 and crest(c["duration_s"]) == 0.0
    assert edge(tmax) == pytest.approx(P.span_l, abs=0.01)
    # "down" gives the imprint: the same shape, negative
    t = np.linspace(0.0, c["duration_s"], 50)
    np.testing.assert_allclose(surface(r, t, Params(direction="down")), -surface(r, t, P))


@pytest.mark.parametrize(("name", "k"), [("4x4", 16), ("8x8", 64)])
def test_frames_axisymmetric_bounded_and_smooth_at_30_fps(name, k):
    sample = get_sample(name)
    length = sample.sample.length_mm
    t = np.arange(0.0, P.duration_s + 1.0, 1.0 / FPS)
    u = generate("impact", sample, t, P)
    assert u.shape == (t.size, k)
    np.testing.assert_array_equal(u, frames(sample, t, P))
    radius = np.round(np.hypot(*sample.node_xy_mm.T), 9)
    for ring in np.unique(radius):
        group = u[:, radius == ring]
        assert group.shape[1] >= 4
        np.testing.assert_allclose(group, group[:, :1].repeat(group.shape[1], axis=1), atol=1e-12)
    assert np.abs(u).max() <= 0.12 * length * (1 + 1e-9)
    assert np.abs(u).max() > 0.05 * length
    assert np.abs(np.diff(u, axis=0)).max() < 0.03 * length
    np.testing.assert_allclose(u[0], 0.0)


def test_params_from_a_table_and_bad_ones_refused():
    p = generator_params("impact", {"speed_m_s": 1.5, "damping": "lamb", "time_scale": 400}, "x.toml")
    assert p.speed_m_s == 1.5 and p.damping == "lamb" and p.time_scale == 400.0
    for key, value in [("speed_m_s", 50.0), ("diameter_mm", -1.0), ("direction", "sideways"), ("damping", "none"),
                       ("amplitude_l", 0.5), ("time_scale", "slow"), ("drop_mm", 2.0)]:
        with pytest.raises(ConfigError, match=rf"x\.toml.*sequence\.params\.{key}"):
            generator_params("impact", {key: value}, "x.toml")
    # too slow to spread past the drop (beta_max = 0.9 We^1/4 <= 1), and too viscous for the law (P >= 1)
    with pytest.raises(ConfigError, match=r"x\.toml.*sequence\.params\.speed_m_s.*beta_max"):
        generator_params("impact", {"speed_m_s": 0.2}, "x.toml")
    with pytest.raises(ConfigError, match=r"x\.toml.*sequence\.params\.nu_m2_s.*impact number"):
        generator_params("impact", {"nu_m2_s": 5e-4}, "x.toml")
