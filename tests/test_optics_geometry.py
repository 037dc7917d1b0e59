"""The reflection geometry of metatwin.core.optics against hand-computed cases, and the loss."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metatwin.control.optics.loss import loss_gradient, loss_terms, smoothed_distance, smoothed_loss
from metatwin.core.errors import ConfigError
from metatwin.core.optics import (
    Rect,
    beam_direction,
    flat_patches,
    patches_from_poses,
    ray_rect,
    reflect,
    screen_rect,
    spot_axes,
    trace_beam,
)

H = 10.0  # screen height above the mirror (mm)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _screen(z: float = H, size: float = 100.0) -> Rect:
    return screen_rect(np.array([0.0, 0.0, z]), np.array([0.0, 0.0, -1.0]), size, size)


def test_beam_direction_and_screen_frame() -> None:
    d = beam_direction(0.0, 30.0)
    assert np.allclose(d, [0.5, 0.0, -math.sqrt(3) / 2])
    assert np.allclose(beam_direction(90.0, 0.0), [0.0, 0.0, -1.0])
    assert np.allclose(beam_direction(90.0, 45.0), [0.0, math.sqrt(0.5), -math.sqrt(0.5)])
    scr = _screen()
    # facing down at the sample: u = +x, v = +y seen from above, normal up (towards a camera above)
    assert np.allclose(scr.u, [1, 0, 0]) and np.allclose(scr.v, [0, 1, 0]) and np.allclose(scr.normal, [0, 0, 1])
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ConfigError):
            beam_direction(bad, 20.0)
    with pytest.raises(ConfigError):
        beam_direction(0.0, 95.0)


def test_flat_mirror() -> None:
    """A beam at 30 deg onto a flat mirror leaves at 30 deg on the other side: the spot on a screen
    H above lies H tan(30) past the hit point."""
    patch = flat_patches(np.array([[0.0, 0.0]]), 2.0)
    d = beam_direction(0.0, 30.0)
    src = np.array([0.0, 0.0, 0.0]) - 50.0 * d
    tr = trace_beam(src, d, 0.2, patch, _screen())
    assert tr.status == "hit" and tr.patch == 0
    assert np.allclose(tr.hit_mm, [0.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(tr.reflected, [0.5, 0.0, math.sqrt(3) / 2])
    assert np.allclose(tr.spot_mm, [H * math.tan(math.radians(30)), 0.0])
    # footprint: 0.2 / cos(30) along x, 0.2 across: margin 1 - 0.2 / cos(30)
    assert tr.edge_margin_mm == pytest.approx(1.0 - 0.2 / math.cos(math.radians(30)))


def test_tilted_mirror() -> None:
    """Straight down onto a mirror tilted by a about y: the reflection turns by 2a, the spot
    lands at H tan(2a) (the mirror's centre at the origin)."""
    a = math.radians(7.0)
    patch = patches_from_poses(np.zeros((1, 3)), _rot_y(a)[None], 2.0)
    d = np.array([0.0, 0.0, -1.0])
    tr = trace_beam(np.array([0.0, 0.0, 30.0]), d, 0.1, patch, _screen())
    assert tr.ok
    assert np.allclose(tr.reflected, [math.sin(2 * a), 0.0, math.cos(2 * a)])
    assert np.allclose(tr.spot_mm, [H * math.tan(2 * a), 0.0])
    # off-centre on the tilted mirror: hit at x = 0.5, z = -0.5 tan(a)
    tr2 = trace_beam(np.array([0.5, 0.0, 30.0]), d, 0.1, patch, _screen())
    assert np.allclose(tr2.hit_mm, [0.5, 0.0, -0.5 * math.tan(a)])
    assert np.allclose(tr2.spot_mm, [0.5 + (H + 0.5 * math.tan(a)) * math.tan(2 * a), 0.0])
    # the angle of incidence equals the angle of reflection, and the ray keeps unit length
    n = patch[0].normal
    r = reflect(d, n)
    assert float(np.linalg.norm(r)) == pytest.approx(1.0)
    assert float(-d @ n) == pytest.approx(float(r @ n))


def test_miss_multiple_off_screen() -> None:
    patches = flat_patches(np.array([[0.0, 0.0], [5.0, 0.0]]), 2.0)
    down = np.array([0.0, 0.0, -1.0])
    assert trace_beam(np.array([2.5, 0.0, 20.0]), down, 0.1, patches, _screen()).status == "miss"
    assert trace_beam(np.array([1.05, 0.0, 20.0]), down, 0.1, patches, _screen()).status == "miss"
    hit = trace_beam(np.array([0.95, 0.0, 20.0]), down, 0.1, patches, _screen())
    assert hit.ok and hit.patch == 0 and hit.edge_margin_mm == pytest.approx(0.05 - 0.1)
    # one patch above the other: the ray crosses both, which is reported, not guessed
    stacked = [*flat_patches(np.array([[0.0, 0.0]]), 2.0), *flat_patches(np.array([[0.0, 0.0]]), 2.0, z_mm=1.0)]
    assert trace_beam(np.array([0.0, 0.0, 20.0]), down, 0.1, stacked, _screen()).status == "multiple"
    # a screen too small for the reflected beam, and one below the mirror
    d = beam_direction(0.0, 40.0)
    src = -50.0 * d
    assert trace_beam(src, d, 0.1, patches[:1], _screen(size=10.0)).status == "off screen"
    assert trace_beam(src, d, 0.1, patches[:1], _screen(z=-H)).status == "off screen"
    assert ray_rect(np.zeros(3), np.array([1.0, 0.0, 0.0]), patches[0]) is None  # parallel to it


def test_spot_ellipse() -> None:
    scr = _screen()
    major, a, b = spot_axes(np.array([math.sin(0.3), 0.0, math.cos(0.3)]), scr, 0.25)
    assert np.allclose(major, [1, 0, 0]) and a == pytest.approx(0.25 / math.cos(0.3)) and b == 0.25


def test_loss_and_gradient_against_finite_differences() -> None:
    rng = np.random.default_rng(3)
    p = 12
    jac = rng.normal(size=(2, p))
    g5 = rng.normal(size=p) * 0.3
    d0, u0, target = np.array([1.2, -0.7]), -0.3, -0.5
    w_o, w_s = 1.3, 17.0

    def loss(v: np.ndarray, s: float) -> float:
        return smoothed_loss(d0 + jac @ v, u0 + g5 @ v, target, w_o, w_s, s)

    terms = loss_terms(d0, u0, target, w_o, w_s)
    assert terms.optic == pytest.approx(w_o * math.hypot(1.2, 0.7))
    assert terms.shape == pytest.approx(w_s * 0.2**2)
    assert terms.total == pytest.approx(loss(np.zeros(p), 0.0))
    for s in (0.0, 0.05):
        v = rng.normal(size=p) * 0.05
        g = loss_gradient(d0 + jac @ v, jac, u0 + g5 @ v, g5, target, w_o, w_s, s)
        h = 1e-6
        fd = np.array([(loss(v + h * e, s) - loss(v - h * e, s)) / (2 * h) for e in np.eye(p)])
        assert np.allclose(g, fd, rtol=1e-6, atol=1e-7)
    # the rounded cone: below the true distance by less than s, equal to it far away
    assert smoothed_distance(np.zeros(2), 0.05) == 0.0
    assert 0.0 < 1.0 - smoothed_distance(np.array([1.0, 0.0]), 0.05) < 0.05
    # at the overlap with no rounding the optical part is a subgradient of 0
    g0 = loss_gradient(np.zeros(2), jac, target, g5, target, w_o, w_s, 0.0)
    assert np.allclose(g0, 0.0)
