"""A drop hitting a solid: falling, spreading, recoil, capillary oscillation, rest (paper Fig. 2b, c).

The surface takes the axisymmetric shape of the drop's free surface, centred on the sample (sign
``direction = "up"``, the liquid's height above the wall, as the paper's samples show the drop's 3D
surface; ``"down"`` gives the imprint the drop presses into the surface). The stages:

1. falling: the drop's cap approaches and presses on the wall; the shape at contact (a cap one drop
   diameter D0 across, ``beta = 1``) rises from flat with a minimum-jerk ramp over the time the drop
   takes to fall one diameter, ``t_fall = D0 / U``;
2. spreading: from contact the drop's extent seen from above, ``D(t) = beta(t) D0``, grows to
   ``beta_max`` at ``t_max``. ``beta_max = 0.9 We^(1/4)``, ``We = rho U^2 D0 / sigma``, the law of
   Clanet, Béguin, Richard & Quéré (2004, J. Fluid Mech. 517, 199-208) for low-viscosity drops,
   valid while their impact number ``P = We Re^(-4/5)`` is below 1 (``Re = U D0 / nu``; beyond,
   viscosity limits the spreading, ``beta_max ~ Re^(1/5)``). ``t_max = spread_time_ratio * D0 / U``
   with the ratio 1 by default: the drop is stopped within the inertial time ``D0 / U``, the time
   scale behind Clanet et al.'s effective deceleration ``U^2 / D0``. ``beta`` rises as
   ``1 + (beta_max - 1) r(t / t_max)``, ``r`` the minimum-jerk profile plus a ``x^3 (x - 1)^2`` term
   that matches the recoil's acceleration at ``t_max`` (``beta`` is C2 there);
3. recoil, oscillation and rest: ``beta`` relaxes to the equilibrium cap's ``beta_eq`` (a spherical
   cap of the drop's volume at ``contact_angle_deg``) as a damped oscillator released at rest,
   ``beta_eq + (beta_max - beta_eq) exp(-gamma s) (cos(omega_2 s) + gamma / omega_2 sin(omega_2 s))``,
   ``s = t - t_max``: the first half-period is the recoil (the drop gathers back past ``beta_eq``,
   narrower and taller), then the vibration decays to rest. ``omega_2`` is Rayleigh's (1879, Proc. R.
   Soc. Lond. 29, 71) frequency of the l = 2 mode, ``omega_l^2 = l (l - 1)(l + 2) sigma / (rho R^3)``,
   ``R = D0 / 2`` (a free drop's; a drop on a wall oscillates somewhat lower, Strani & Sabetta 1984,
   J. Fluid Mech. 141);
   the zero crossings of ``beta - beta_eq`` are exactly ``pi / omega_2`` apart. The decay rate
   ``gamma`` is ``damping_ratio * omega_2`` (``damping = "ratio"``, default 0.25, a stated choice:
   the recoil and two or three visible swings, as on a wall, where the boundary layer and the
   contact line damp the drop far faster than in free flight) or Lamb's viscous rate for a free
   drop ``(l - 1)(2 l + 1) nu / R^2`` (``damping = "lamb"``: 5 nu / R^2 = 5 1/s for water at
   D0 = 2 mm, about a hundred periods to settle). The sequence ends once the oscillation's
   envelope is down to ``settle_fraction``; later times hold that shape.

The l = 2 mode shows on the surface as the drop turning oblate and prolate: the extent oscillates
with ``beta`` and the height in antiphase, by volume conservation. The profile over the current
footprint radius ``a = beta D0 / 2``, ``rho = r / a``::

    h(r, t) = m(t) V / (2 pi a^2) * (1 - rho^2)^2 [(1 - eps) 4 (1 + 2 rho^2) + eps 990 rho^16]   (rho < 1)

a smooth, flat-topped cap with zero slope at its edge (first term) and a rim near ``rho = 0.89``
(second term), each term normalised to the drop's volume V (``m``, the minimum-jerk ramp of the
fall, is 1 from contact on: the volume is conserved). The rim's share ``eps`` rises with
the spreading, ``rim_fraction * S((beta - beta_eq) / (beta_max - beta_eq))`` (S the clipped
minimum-jerk ramp), so the lamella at its widest is a thin film with its rim at the edge and the
drop at rest is a plain cap; the rim moves out and back with ``beta``.

Scales: laterally ``beta_max D0`` maps onto ``span_l`` L (0.9 L by default: at its widest the rim
passes the 4x4's corner nodes and the footprint ends just inside the clamped edges); vertically the
tallest moment of the whole event (the recoil's narrowest, or the contact) maps onto ``amplitude_l`` L
(0.12 L; the spread lamella is thin, so its rim stands about a quarter as high, as the volume says).
Time is slowed by ``time_scale`` (default 300): a real 2 mm drop at 1 m/s spreads in 2 ms and
oscillates at 121 Hz, far past the device's first mode (~20 Hz) and the cameras' 30 fps. Slowed
300 times, the fall and the spreading take 0.6 s each (18 frames), the oscillation runs at 0.40 Hz
(74 frames a period) and the whole event lasts 8.5 s; the surface changes by at most 0.023 L per
frame (0.011 L at the 4x4's nodes, 0.021 L at the 8x8's), and the device, which settles in
< 70 ms, follows the shapes frame by frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from metatwin.control.config import choice, number
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = ["Params", "characteristics", "frames", "profile", "spreading_ratio", "surface"]

Array = NDArray[np.float64]

#: Clanet et al. (2004): beta_max = CLANET_PREFACTOR * We^(1/4)
CLANET_PREFACTOR = 0.9
#: the oscillation mode (Rayleigh's l = 2, the drop's fundamental)
MODE_L = 2
#: the rim term rho^RIM_POWER (1 - rho^2)^2 peaks at rho = sqrt(RIM_POWER / (RIM_POWER + 4))
RIM_POWER = 16
#: 1 / integral_0^1 rho^(RIM_POWER+1) (1 - rho^2)^2 drho = 2 / B(RIM_POWER / 2 + 1, 3)
_RIM_NORM = 990.0
#: 1 / integral_0^1 rho (1 - rho^2)^2 (1 + 2 rho^2) drho
_CAP_NORM = 4.0
#: above this |k| the spreading's acceleration-matching term would make beta(t) non-monotone
_K_LIMIT = 20.0


@dataclass(frozen=True)
class Params:
    """The impact sequence's settings (``[sequence.params]`` with ``generator = "impact"``)."""

    diameter_mm: float = number(2.0, 0.1, 10.0, help="drop diameter D0 (mm)")
    speed_m_s: float = number(1.0, 0.05, 10.0, help="impact speed U (m/s)")
    sigma_n_m: float = number(0.072, 0.001, 1.0, help="surface tension sigma (N/m)")
    rho_kg_m3: float = number(1000.0, 100.0, 20000.0, help="liquid density rho (kg/m^3)")
    nu_m2_s: float = number(1.0e-6, 1.0e-7, 1.0e-3, help="kinematic viscosity nu (m^2/s)")
    contact_angle_deg: float = number(75.0, 20.0, 160.0, help="equilibrium contact angle of the cap at rest (deg)")
    spread_time_ratio: float = number(1.0, 0.3, 3.0, help="t_max U / D0: time to beta_max in inertial times")
    damping: str = choice("ratio", ("ratio", "lamb"), help="decay rate: damping_ratio * omega_2, or Lamb's")
    damping_ratio: float = number(0.25, 0.01, 0.9, help="decay rate over omega_2 (with damping = 'ratio')")
    settle_fraction: float = number(0.01, 1.0e-4, 0.5, help="the sequence ends when the oscillation is down to this")
    time_scale: float = number(300.0, 1.0, 1.0e5, help="slow-down factor: sequence time over real time")
    span_l: float = number(0.9, 0.1, 1.2, help="footprint diameter at beta_max (fraction of L)")
    amplitude_l: float = number(0.12, 0.0, 0.3, help="height of the tallest moment (fraction of L)")
    rim_fraction: float = number(0.7, 0.0, 0.95, help="share of the volume in the rim at beta_max")
    direction: str = choice("up", ("up", "down"), help="'up': the drop's surface; 'down': its imprint")

    def __post_init__(self) -> None:
        c = _numbers(self)
        if c["impact_number"] >= 1.0:
            raise ConfigError(f"key 'sequence.params.nu_m2_s' got {self.nu_m2_s!r}: the impact number "
                              f"P = We Re^-4/5 = {c['impact_number']:.3g} >= 1 (viscous spreading), outside "
                              "Clanet et al.'s beta_max = 0.9 We^1/4; lower the speed or the viscosity")
        if c["beta_max"] <= max(1.0, c["beta_eq"]) * 1.02:
            raise ConfigError(f"key 'sequence.params.speed_m_s' got {self.speed_m_s!r}: beta_max = "
                              f"{c['beta_max']:.3g} (We = {c['weber']:.3g}) does not spread past the drop and its "
                              f"equilibrium cap (beta_eq = {c['beta_eq']:.3g}); raise the speed or the contact angle")

    @property
    def duration_s(self) -> float:
        """Sequence time (s) from the start of the fall to rest."""
        return float(characteristics(self)["duration_s"])


def _numbers(p: Params) -> dict[str, float]:
    d0 = p.diameter_mm * 1e-3
    u = p.speed_m_s
    radius = 0.5 * d0
    weber = p.rho_kg_m3 * u**2 * d0 / p.sigma_n_m
    reynolds = u * d0 / p.nu_m2_s
    th = math.radians(p.contact_angle_deg)
    # spherical cap of the drop's volume pi D0^3 / 6 at contact angle th: base diameter beta_eq D0
    beta_eq = 2.0 * math.sin(th) / (2.0 * (2.0 - 3.0 * math.cos(th) + math.cos(th) ** 3)) ** (1.0 / 3.0)
    ell = MODE_L
    omega = math.sqrt(ell * (ell - 1) * (ell + 2) * p.sigma_n_m / (p.rho_kg_m3 * radius**3))
    lamb = (ell - 1) * (2 * ell + 1) * p.nu_m2_s / radius**2
    gamma = lamb if p.damping == "lamb" else p.damping_ratio * omega
    t_max = p.spread_time_ratio * d0 / u
    t_fall = d0 / u
    t_settle = math.log(1.0 / p.settle_fraction) / gamma
    return {"weber": weber, "reynolds": reynolds, "impact_number": weber * reynolds**-0.8,
            "beta_max": CLANET_PREFACTOR * weber**0.25, "beta_eq": beta_eq,
            "omega2_rad_s": omega, "f2_hz": omega / (2.0 * math.pi), "lamb_rate_1_s": lamb, "decay_rate_1_s": gamma,
            "t_fall_phys_s": t_fall, "t_max_phys_s": t_max, "t_end_phys_s": t_max + t_settle}


def characteristics(params: Params) -> dict[str, float]:
    """The impact's numbers: dimensionless groups, beta's, real and sequence time scales.

    Keys: ``weber``, ``reynolds``, ``impact_number`` (P = We Re^-4/5), ``beta_max``, ``beta_eq``,
    ``omega2_rad_s`` and ``f2_hz`` (Rayleigh's l = 2, real time), ``lamb_rate_1_s``,
    ``decay_rate_1_s`` (gamma, real time), ``t_fall_phys_s``, ``t_max_phys_s`` (from contact),
    ``t_end_phys_s`` (real s); ``contact_s``, ``beta_max_s`` (times of contact and of beta_max),
    ``duration_s`` (sequence s), ``f2_sequence_hz`` (the oscillation's frequency in sequence time).
    """
    c = _numbers(params)
    k = params.time_scale
    c["contact_s"] = c["t_fall_phys_s"] * k
    c["beta_max_s"] = (c["t_fall_phys_s"] + c["t_max_phys_s"]) * k
    c["duration_s"] = (c["t_fall_phys_s"] + c["t_end_phys_s"]) * k
    c["f2_sequence_hz"] = c["f2_hz"] / k
    return c


def _ramp(x: Array) -> Array:
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(x**3 * (10.0 - 15.0 * x + 6.0 * x**2))


def _state(times_s: Array, p: Params) -> tuple[Array, Array, Array]:
    """``(m, beta, eps)`` at sequence times (s): volume fraction on the wall, spreading ratio, rim share."""
    c = _numbers(p)
    t = np.asarray(times_s, dtype=float) / p.time_scale - c["t_fall_phys_s"]  # real s from contact
    t = np.minimum(t, c["t_end_phys_s"])
    t_fall, t_max = c["t_fall_phys_s"], c["t_max_phys_s"]
    bmax, beq = c["beta_max"], c["beta_eq"]
    om, ga = c["omega2_rad_s"], c["decay_rate_1_s"]
    m = _ramp((t + t_fall) / t_fall)
    # spreading: 1 + (bmax - 1) [S(x) + k/2 x^3 (x - 1)^2], k matching the recoil's acceleration at t_max
    k = max(-(bmax - beq) * (om**2 + ga**2) * t_max**2 / (bmax - 1.0), -_K_LIMIT)
    x = np.clip(t / t_max, 0.0, 1.0)
    rise = 1.0 + (bmax - 1.0) * (_ramp(x) + 0.5 * k * x**3 * (x - 1.0) ** 2)
    s = np.maximum(t - t_max, 0.0)
    relax = beq + (bmax - beq) * np.exp(-ga * s) * (np.cos(om * s) + ga / om * np.sin(om * s))
    beta = np.where(t <= t_max, rise, relax)
    eps = p.rim_fraction * _ramp((beta - beq) / (bmax - beq))
    return m, beta, eps


def profile(rho: NDArray[np.float64], eps: NDArray[np.float64]) -> NDArray[np.float64]:
    """The shape ``(1 - rho^2)^2 [(1 - eps) 4 (1 + 2 rho^2) + eps 990 rho^16]`` (zero for rho >= 1).

    ``rho`` is the radius over the footprint radius; each term integrates to 1 over the unit disc
    with weight ``rho d rho``, so ``V / (2 pi a^2) * profile`` holds the volume V.
    """
    rho = np.asarray(rho, dtype=float)
    eps = np.asarray(eps, dtype=float)
    edge = np.clip(1.0 - rho**2, 0.0, None) ** 2
    return np.asarray(edge * ((1.0 - eps) * _CAP_NORM * (1.0 + 2.0 * rho**2) + eps * _RIM_NORM * rho**RIM_POWER))


@lru_cache(maxsize=64)
def _tallest(p: Params) -> float:
    """The largest ``m / beta^2 * profile`` over the event (the tallest moment's height)."""
    c = characteristics(p)
    om = c["omega2_rad_s"]
    t = np.linspace(0.0, c["duration_s"], 4001)
    # the moments that can be tallest: contact, beta_max, the recoil's narrowest
    t = np.concatenate([t, [c["contact_s"], c["beta_max_s"], c["beta_max_s"] + math.pi / om * p.time_scale]])
    m, beta, eps = _state(t, p)
    rho = np.concatenate([np.linspace(0.0, 1.0, 401), [math.sqrt(RIM_POWER / (RIM_POWER + 4.0))]])
    h = m[:, None] / beta[:, None] ** 2 * profile(rho[None, :], eps[:, None])
    return float(h.max())


def spreading_ratio(t_s: NDArray[np.float64], params: Params) -> NDArray[np.float64]:
    """beta(t) = D(t) / D0 at sequence times ``t_s`` (s from the start of the fall).

    D is the drop's extent seen from above: D0 while it falls, the footprint once it spreads.
    """
    return _state(np.asarray(t_s, dtype=float), params)[1]


def surface(r_norm: NDArray[np.float64], t_s: NDArray[np.float64], params: Params) -> NDArray[np.float64]:
    """(T, N) surface heights (fraction of L) at radii ``r_norm`` = 2 r / L and sequence times ``t_s`` (s)."""
    c = _numbers(params)
    m, beta, eps = _state(np.atleast_1d(np.asarray(t_s, dtype=float)), params)
    r = np.asarray(r_norm, dtype=float)
    # the footprint radius in units of L / 2: span_l * beta / beta_max
    rho = r[None, :] * c["beta_max"] / (params.span_l * beta[:, None])
    h = m[:, None] / beta[:, None] ** 2 * profile(rho, eps[:, None])
    sign = 1.0 if params.direction == "up" else -1.0
    return np.asarray(sign * params.amplitude_l * h / _tallest(params))


def frames(sample: Sample, times_s: NDArray[np.float64], params: Params) -> NDArray[np.float64]:
    """(T, K) node displacements (mm) at ``times_s`` (s), node order ``sample.node_names``."""
    length = sample.sample.length_mm
    r_norm = 2.0 * np.hypot(sample.node_xy_mm[:, 0], sample.node_xy_mm[:, 1]) / length
    return np.asarray(length * surface(r_norm, times_s, params), dtype=float)
