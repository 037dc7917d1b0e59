"""The morph sequence (paper Fig. 1d): minimum-jerk phases, analytic derivatives, frames at 30 fps."""

from __future__ import annotations

import numpy as np
import pytest

from metatwin.control.sequences import generate, generator_params
from metatwin.control.sequences.morph import PHASES, Params, frames, minimum_jerk, phase_bounds_s, trajectory
from metatwin.core.errors import ConfigError
from metatwin.core.samples import get_sample

P = Params()
BOUNDS = phase_bounds_s(P)
FPS = 30.0


def _interior_times(n: int = 400) -> np.ndarray:
    """Times strictly inside the phases (away from the boundaries, where the profile is C2 only)."""
    t = np.linspace(0.0, P.duration_s, n)
    keep = np.min(np.abs(t[:, None] - BOUNDS[None, :]), axis=1) > 1e-3
    return t[keep]


def test_minimum_jerk_profile_and_its_derivatives():
    tau = np.linspace(0.0, 1.0, 1001)
    s, ds, dds = minimum_jerk(tau)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(ds, np.gradient(s, tau), atol=1e-3)
    np.testing.assert_allclose(dds[1:-1], np.gradient(ds, tau)[1:-1], atol=2e-2)
    assert ds[0] == ds[-1] == 0.0 and dds[0] == dds[-1] == 0.0
    assert np.all(np.diff(s) >= 0.0)


@pytest.mark.parametrize(("value", "rate", "accel"), [
    ("amplitude", "amplitude_rate", "amplitude_accel"),
    ("centre", "velocity", "acceleration"),
    ("width", "width_rate", "width_accel"),
])
def test_analytic_derivatives_equal_finite_differences(value, rate, accel):
    t = _interior_times()
    h = 1e-4
    lo, mid, hi = trajectory(t - h, P), trajectory(t, P), trajectory(t + h, P)
    fd_rate = (hi[value] - lo[value]) / (2 * h)
    fd_accel = (hi[value] - 2 * mid[value] + lo[value]) / h**2
    scale_r = np.abs(mid[rate]).max()
    scale_a = np.abs(mid[accel]).max()
    assert scale_r > 0 and scale_a > 0
    np.testing.assert_allclose(mid[rate], fd_rate, atol=1e-5 * scale_r + 1e-9)
    np.testing.assert_allclose(mid[accel], fd_accel, atol=2e-3 * scale_a + 1e-7)
    # the rate and acceleration are continuous: no jump across any sample step
    dense = np.linspace(-0.5, P.duration_s + 0.5, 20001)
    tr = trajectory(dense, P)
    step = dense[1] - dense[0]
    assert np.abs(np.diff(tr[value], axis=0)).max() <= 1.01 * scale_r * step + 1e-12
    assert np.abs(np.diff(tr[rate], axis=0)).max() <= 1.01 * scale_a * step + 1e-12


def test_zero_velocity_and_acceleration_at_phase_boundaries():
    tr = trajectory(BOUNDS, P)
    for key in ("amplitude_rate", "amplitude_accel", "velocity", "acceleration", "width_rate", "width_accel"):
        np.testing.assert_allclose(tr[key], 0.0, atol=1e-12, err_msg=key)
    # and at the boundaries the rates approach zero from both sides
    near = trajectory(np.concatenate([BOUNDS - 1e-3, BOUNDS + 1e-3]), P)
    assert np.abs(near["velocity"]).max() < 1e-4 and np.abs(near["amplitude_rate"]).max() < 1e-4


def test_four_phases_one_bump_then_two():
    mids = 0.5 * (BOUNDS[:-1] + BOUNDS[1:])
    tr = trajectory(mids, P)
    assert [PHASES[i] for i in tr["phase"]] == list(PHASES)
    assert list(tr["count"]) == [1, 1, 1, 2]
    ends = trajectory(BOUNDS, P)
    amp = P.amplitude_l
    # grow: 0 -> A at the centre (two coincident halves)
    np.testing.assert_allclose(ends["amplitude"][0], 0.0)
    np.testing.assert_allclose(ends["amplitude"][1].sum(), amp)
    np.testing.assert_allclose(ends["centre"][:2], 0.0, atol=1e-12)
    # move: away from the centre mid-phase, on the circle of radius r about (r, 0)
    moving = trajectory(np.linspace(BOUNDS[1], BOUNDS[2], 50), P)["centre"][:, 0]
    np.testing.assert_allclose(np.hypot(moving[:, 0] - P.radius_norm, moving[:, 1]), P.radius_norm, atol=1e-12)
    assert np.hypot(*trajectory(np.array([mids[1]]), P)["centre"][0, 0]) == pytest.approx(2 * P.radius_norm)
    # split: two centres split_norm apart, each of amplitude A
    c = ends["centre"][3]
    assert np.hypot(*(c[0] - c[1])) == pytest.approx(P.split_norm)
    np.testing.assert_allclose(ends["amplitude"][3], [amp, amp])
    # oscillate: out of phase, back to A at the end
    osc = trajectory(np.linspace(BOUNDS[3], BOUNDS[4], 400), P)["amplitude"]
    np.testing.assert_allclose(osc.sum(axis=1), 2 * amp, atol=1e-12)
    assert osc[:, 0].max() > amp * (1 + 0.9 * P.oscillation_depth)
    assert osc[:, 0].min() < amp * (1 - 0.9 * P.oscillation_depth)
    np.testing.assert_allclose(ends["amplitude"][4], [amp, amp])


def test_surface_shows_one_peak_then_two():
    s = np.linspace(-1, 1, 121)
    gx, gy = np.meshgrid(s, s)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=-1)

    def peaks(t: float) -> int:
        tr = trajectory(np.array([t]), P)
        z = sum(tr["amplitude"][0, k] * np.exp(-np.sum((pts - tr["centre"][0, k]) ** 2, axis=1) / tr["width"][0] ** 2)
                for k in range(2)).reshape(gx.shape)
        inner = z[1:-1, 1:-1]
        nb = np.stack([z[1 + i:z.shape[0] - 1 + i, 1 + j:z.shape[1] - 1 + j]
                       for i in (-1, 0, 1) for j in (-1, 0, 1) if i or j])  # 8 neighbours
        return int(np.sum((inner > nb.max(axis=0)) & (inner > 0.1 * z.max())))

    mids = 0.5 * (BOUNDS[:-1] + BOUNDS[1:])
    assert [peaks(t) for t in mids] == [1, 1, 1, 2]  # mid-split the two halves still share one maximum
    assert peaks(BOUNDS[3]) == 2 and peaks(BOUNDS[-1] + 5.0) == 2
    # the reported count follows the surface, away from the moment the maxima part
    t = np.linspace(0.0, P.duration_s, 97)[1:]  # t = 0 is flat
    tr = trajectory(t, P)
    apart = np.hypot(*(tr["centre"][:, 0] - tr["centre"][:, 1]).T)
    clear = np.abs(apart - np.sqrt(2.0) * tr["width"]) > 0.05
    assert [peaks(x) for x in t[clear]] == list(tr["count"][clear])
    assert set(tr["count"][t < BOUNDS[2]]) == {1} and set(tr["count"][t > BOUNDS[3]]) == {2}


@pytest.mark.parametrize(("name", "k"), [("4x4", 16), ("8x8", 64)])
def test_frames_shape_bounds_and_smoothness_at_30_fps(name, k):
    sample = get_sample(name)
    length = sample.sample.length_mm
    t = np.arange(0.0, P.duration_s + 1.0, 1.0 / FPS)
    u = frames(sample, t, P)
    assert u.shape == (t.size, k)
    np.testing.assert_array_equal(generate("morph", sample, t, P), u)
    assert np.abs(u).max() <= 0.12 * length * (1 + 1e-9)
    assert np.abs(np.diff(u, axis=0)).max() < 0.03 * length
    np.testing.assert_allclose(u[0], 0.0)
    # past the end the last shape holds
    np.testing.assert_allclose(frames(sample, np.array([P.duration_s, P.duration_s + 10.0]), P)[1],
                               frames(sample, np.array([P.duration_s]), P)[0])


def test_params_from_a_table_and_bad_ones_refused():
    p = generator_params("morph", {"grow_s": 1.5, "loops": 2, "oscillation_hz": 2}, "x.toml")
    assert p.grow_s == 1.5 and p.loops == 2 and p.oscillation_hz == 2.0
    for key, value in [("grow_s", 0.0), ("oscillation_hz", 25.0), ("amplitude_l", 0.5), ("loops", 1.5),
                       ("width", 0.4), ("radius_norm", "big")]:
        with pytest.raises(ConfigError, match=rf"x\.toml.*sequence\.params\.{key}"):
            generator_params("morph", {key: value}, "x.toml")
    with pytest.raises(ConfigError, match=r"x\.toml.*sequence\.params\.oscillation_depth"):
        generator_params("morph", {"amplitude_l": 0.2, "oscillation_depth": 1.0}, "x.toml")
