"""A Gaussian bump that grows, moves around, splits in two and oscillates (paper Fig. 1d).

The paper's Fig. 1d drives the 4x4 and 8x8 samples through "four phases: growing up, moving around,
splitting and oscillating, with a prescribed control of the instantaneous velocity and acceleration".
Here the surface is a sum of two Gaussian terms in the normalised coordinates ``s = 2x/L``,
``t = 2y/W`` (the sample spans [-1, 1] x [-1, 1])::

    u_i(t) = L * sum_k a_k(t) * exp(-|p_i - c_k(t)|^2 / w(t)^2)      (mm)

with amplitudes ``a_k`` in fractions of L, centres ``c_k`` in normalised coordinates and a width
``w`` (normalised). While the two terms coincide they carry half the amplitude each, so the surface
shows one bump; the split moves them apart. Every transition follows the minimum-jerk profile

    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,   s' = 30 tau^2 (1 - tau)^2,   s'' = 60 tau (1 - tau)(1 - 2 tau),

zero velocity and acceleration at both ends of a phase, so positions, velocities and accelerations
are continuous; :func:`trajectory` gives all three analytically.

Phases (durations ``grow_s``, ``move_s``, ``split_s``, ``oscillate_s``, back to back from t = 0):

1. grow: the bump rises at the centre, amplitude 0 -> A;
2. move: the bump travels ``loops`` times around a circle of radius ``radius_norm`` through the
   sample centre (the circle's centre at (``radius_norm``, 0)), back to the centre;
3. split: the bump parts into two that move apart symmetrically along ``split_angle_deg`` to
   ``split_norm`` apart; each term's amplitude rises from A/2 to A (the two halves sum to A while
   they coincide, each keeps A once apart, and the surface's peak stays within 1.2 A in between),
   and the width goes from ``width_norm`` to ``split_width_norm``;
4. oscillate: the two bumps' amplitudes swing out of phase, ``A (1 +/- m e(t) sin(2 pi f t'))``,
   ``t'`` the time since the phase began, under an envelope ``e`` that rises and falls with
   minimum-jerk ramps over ``ramp_fraction`` of the phase each, so the phase starts and ends with
   zero rate and zero acceleration. ``f`` is bounded to 5 Hz, well below the 4x4's first mode
   (~20 Hz at 0 V).

Times before 0 give a flat surface; times after the last phase hold the last shape (two bumps of
amplitude A). The defaults last 12 s and peak at A (1 + m) = 0.12 L; the surface changes by less
than 0.01 L per frame at 30 fps, against a device that settles in < 70 ms, so the device follows the
motion frame by frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.control.config import number
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = ["PHASES", "Params", "frames", "minimum_jerk", "phase_bounds_s", "trajectory"]

#: phase names, in order; ``trajectory(...)["phase"]`` indexes this tuple
PHASES = ("grow", "move", "split", "oscillate")

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Params:
    """The morph sequence's settings (``[sequence.params]`` with ``generator = "morph"``)."""

    grow_s: float = number(2.0, 0.1, 600.0, help="duration of the grow phase (s)")
    move_s: float = number(4.0, 0.1, 600.0, help="duration of the move phase (s)")
    split_s: float = number(2.0, 0.1, 600.0, help="duration of the split phase (s)")
    oscillate_s: float = number(4.0, 0.1, 600.0, help="duration of the oscillate phase (s)")
    amplitude_l: float = number(0.08, -0.2, 0.2, help="bump amplitude A (fraction of L; < 0: a dip)")
    width_norm: float = number(0.5, 0.1, 2.0, help="Gaussian 1/e radius w before the split (normalised)")
    split_width_norm: float = number(0.4, 0.1, 2.0, help="each bump's width after the split (normalised)")
    radius_norm: float = number(0.3, 0.0, 0.5, help="radius of the circle the bump travels (normalised)")
    loops: int = number(1, 0, 5, help="times around the circle in the move phase")
    split_norm: float = number(1.0, 0.0, 1.8, help="distance between the two centres after the split (normalised)")
    split_angle_deg: float = number(45.0, -180.0, 180.0, help="direction of the split axis from +x (deg)")
    oscillation_hz: float = number(1.0, 0.1, 5.0, help="frequency f of the out-of-phase oscillation (Hz)")
    oscillation_depth: float = number(0.5, 0.0, 1.0, help="depth m of the oscillation (fraction of A)")
    ramp_fraction: float = number(0.25, 0.05, 0.5, help="envelope ramp time (fraction of the oscillate phase)")

    def __post_init__(self) -> None:
        peak = abs(self.amplitude_l) * (1.0 + self.oscillation_depth)
        if peak > 0.3:
            raise ConfigError(f"key 'sequence.params.oscillation_depth' got {self.oscillation_depth!r}: the peak "
                              f"|amplitude_l| (1 + depth) = {peak:.3g} L is past the device's reach (0.3 L)")

    @property
    def duration_s(self) -> float:
        """Total duration of the four phases (s)."""
        return self.grow_s + self.move_s + self.split_s + self.oscillate_s


def minimum_jerk(tau: NDArray[np.float64]) -> tuple[Array, Array, Array]:
    """``(s, ds/dtau, d2s/dtau2)`` of the minimum-jerk profile at ``tau`` (clipped to [0, 1])."""
    tau = np.asarray(tau, dtype=float)
    inside = (tau > 0.0) & (tau < 1.0)
    x = np.clip(tau, 0.0, 1.0)
    s = x**3 * (10.0 - 15.0 * x + 6.0 * x**2)
    ds = np.where(inside, 30.0 * x**2 * (1.0 - x) ** 2, 0.0)
    dds = np.where(inside, 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x), 0.0)
    return s, ds, dds


def _ramp(t: Array, t0: float, duration: float) -> tuple[Array, Array, Array]:
    """Minimum-jerk ramp 0 -> 1 over ``[t0, t0 + duration]`` (s) and its first two time derivatives."""
    s, ds, dds = minimum_jerk((t - t0) / duration)
    return s, ds / duration, dds / duration**2


def phase_bounds_s(params: Params) -> NDArray[np.float64]:
    """The five phase boundaries (s): start, end of grow, move, split and oscillate."""
    return np.cumsum([0.0, params.grow_s, params.move_s, params.split_s, params.oscillate_s])


def trajectory(times_s: NDArray[np.float64], params: Params) -> dict[str, NDArray]:
    """The bumps' state at ``times_s`` (s), with analytic first and second time derivatives.

    Returns (T = ``len(times_s)``; bump index k = 0, 1):

    - ``phase`` (T,) int: index into :data:`PHASES` (0 before the start, 3 after the end);
    - ``count`` (T,) int: bumps the surface shows: 2 once the centres are more than sqrt(2) w apart
      (where two equal Gaussians stop sharing one maximum), else 1;
    - ``amplitude``, ``amplitude_rate``, ``amplitude_accel`` (T, 2): a_k (fraction of L), its rate
      (1/s) and acceleration (1/s^2);
    - ``centre``, ``velocity``, ``acceleration`` (T, 2, 2): c_k (normalised coordinates, [-1, 1]),
      dc_k/dt (1/s) and d2c_k/dt2 (1/s^2), last axis (s, t);
    - ``width``, ``width_rate``, ``width_accel`` (T,): w (normalised), dw/dt (1/s), d2w/dt2 (1/s^2).
    """
    t = np.atleast_1d(np.asarray(times_s, dtype=float))
    n = t.size
    p = params
    b = phase_bounds_s(p)
    amp = p.amplitude_l

    a = np.zeros((n, 2))
    da = np.zeros((n, 2))
    dda = np.zeros((n, 2))
    c = np.zeros((n, 2, 2))
    dc = np.zeros((n, 2, 2))
    ddc = np.zeros((n, 2, 2))

    # grow: both halves at the centre, A/2 each
    g, dg, ddg = _ramp(t, b[0], p.grow_s)
    # split: halves part, each grows from A/2 to A
    sp, dsp, ddsp = _ramp(t, b[2], p.split_s)
    a[:] = (0.5 * amp * (g + sp))[:, None]
    da[:] = (0.5 * amp * (dg + dsp))[:, None]
    dda[:] = (0.5 * amp * (ddg + ddsp))[:, None]

    # move: around the circle r (1 - cos 2 pi n sigma, sin 2 pi n sigma), sigma a minimum-jerk ramp
    sig, dsig, ddsig = _ramp(t, b[1], p.move_s)
    k2 = 2.0 * math.pi * p.loops
    ph = k2 * sig
    r = p.radius_norm
    path = r * np.stack([1.0 - np.cos(ph), np.sin(ph)], axis=-1)
    dpath = r * k2 * np.stack([np.sin(ph), np.cos(ph)], axis=-1)
    ddpath = r * k2**2 * np.stack([np.cos(ph), -np.sin(ph)], axis=-1)
    moving = ((t > b[1]) & (t < b[2]))[:, None]
    pos = path
    vel = np.where(moving, dpath * dsig[:, None], 0.0)
    acc = np.where(moving, ddpath * dsig[:, None] ** 2 + dpath * ddsig[:, None], 0.0)

    # split: +/- (D/2) s u along the split axis
    ang = math.radians(p.split_angle_deg)
    u = np.array([math.cos(ang), math.sin(ang)])
    half = 0.5 * p.split_norm
    for k, sign in enumerate((1.0, -1.0)):
        c[:, k] = pos + sign * half * sp[:, None] * u
        dc[:, k] = vel + sign * half * dsp[:, None] * u
        ddc[:, k] = acc + sign * half * ddsp[:, None] * u

    w = p.width_norm + (p.split_width_norm - p.width_norm) * sp
    dw = (p.split_width_norm - p.width_norm) * dsp
    ddw = (p.split_width_norm - p.width_norm) * ddsp

    # oscillate: A (1 +/- m e sin(omega t')), envelope e = S(tau/q) S((1 - tau)/q)
    dur = p.oscillate_s
    q = p.ramp_fraction
    tau = (t - b[3]) / dur
    e1, de1, dde1 = minimum_jerk(tau / q)
    e2, de2, dde2 = minimum_jerk((1.0 - tau) / q)
    rate = 1.0 / (q * dur)
    e = e1 * e2
    de = rate * (de1 * e2 - e1 * de2)
    dde = rate**2 * (dde1 * e2 - 2.0 * de1 * de2 + e1 * dde2)
    om = 2.0 * math.pi * p.oscillation_hz
    phi = om * (t - b[3])
    sn, cs = np.sin(phi), np.cos(phi)
    osc = amp * p.oscillation_depth * e * sn
    dosc = amp * p.oscillation_depth * (de * sn + e * om * cs)
    ddosc = amp * p.oscillation_depth * (dde * sn + 2.0 * de * om * cs - e * om**2 * sn)
    on = (t > b[3]) & (t < b[4])
    for k, sign in enumerate((1.0, -1.0)):
        a[:, k] += np.where(on, sign * osc, 0.0)
        da[:, k] += np.where(on, sign * dosc, 0.0)
        dda[:, k] += np.where(on, sign * ddosc, 0.0)

    phase = np.clip(np.searchsorted(b[1:4], t, side="right"), 0, 3)
    # two equal Gaussians of width w show two maxima once they are more than sqrt(2) w apart
    apart = np.hypot(*(c[:, 0] - c[:, 1]).T)
    count = np.where(apart > math.sqrt(2.0) * w, 2, 1)
    return {"phase": phase, "count": count, "amplitude": a, "amplitude_rate": da, "amplitude_accel": dda,
            "centre": c, "velocity": dc, "acceleration": ddc, "width": w, "width_rate": dw, "width_accel": ddw}


def frames(sample: Sample, times_s: NDArray[np.float64], params: Params) -> NDArray[np.float64]:
    """(T, K) node displacements (mm) at ``times_s`` (s), node order ``sample.node_names``."""
    tr = trajectory(times_s, params)
    xy = sample.node_xy_mm
    pts = np.stack([2.0 * xy[:, 0] / sample.sample.length_mm, 2.0 * xy[:, 1] / sample.sample.width_mm], axis=-1)
    d2 = np.sum((pts[None, None, :, :] - tr["centre"][:, :, None, :]) ** 2, axis=-1)  # (T, 2, K)
    bumps = tr["amplitude"][:, :, None] * np.exp(-d2 / tr["width"][:, None, None] ** 2)
    return np.asarray(sample.sample.length_mm * bumps.sum(axis=1), dtype=float)
