"""The 2-D profile of a drop dripping from a nozzle: growth to the critical volume, then pinch-off (Fig. 2a).

The paper's Fig. 2a drives the 1x8 beam array through "the 2-dimensional profile of a droplet dripping
from a nozzle. Shapes I-III describe the growing of a pendant drop to its critical volume. Shapes IV-V
capture the following pinch-off process". The surface is the ceiling the nozzle opens into: the
nozzle's axis is the line y = 0 of the sample, the drop hangs downwards (negative z) and the lateral
coordinate of the profile is y, across the beams. A node at lateral distance r = |y| from the axis
shows minus the depth, below the nozzle plane, of the drop's lower outline at radius r; a node
outside the drop stays at 0 (the flat ceiling).

**Pendant drops (shapes I-III).** An axisymmetric drop hanging from the rim of a nozzle of radius
r_n obeys the Young-Laplace equation. In arc length s from the apex, with lengths in units of the
capillary length a = sqrt(sigma / (rho g)), the apex radius of curvature b and z measured upward
from the apex (Padday & Pitt 1973; Hartland & Hartley 1976)::

    x' = cos(phi),   z' = sin(phi),   phi' = 2 / b - z - sin(phi) / x,   V' = pi x^2 sin(phi)

with x = z = phi = V = 0 at the apex and sin(phi) / x -> 1 / b there. The sum of the principal
curvatures is the Laplace pressure 2 / b at the apex minus the hydrostatic drop z above it: the
liquid's pressure falls with height, so in this upward frame the gravity term is -z (the "+z" form
of the same equation holds with z measured downward, as for a sessile drop). A drop is the profile
up to a point where it meets the nozzle's rim, x = r_n; its height H is z there and its volume V
the liquid below the nozzle plane. Every drop satisfies the force balance on that plane::

    V = 2 pi r_n sin(phi_c) - pi r_n^2 (2 / b - H)    (weight = surface tension - pressure on the plane)

The drops on one nozzle form a one-parameter family, traced here by continuation in the plane of
r_n / b and H from the flat interface (H = 0): shallow caps meet the rim on the first outward
crossing; past the hemisphere the drop bulges beyond the rim and meets it on the profile's first
return; the bulge grows and, for r_n of order 0.5 a, the profile narrows below r_n in a neck under
the rim and meets the rim as it widens again above the neck. Along the family the volume rises to a
maximum, the critical volume V_c: a drop fed by volume from a nozzle has no static shape beyond it
(Padday & Pitt 1973, the limit of stability of pendant drops; the volume maximum is where the stable
branch ends). For the default r_n = 0.5 a (water, a = 2.7 mm, from a nozzle 2.7 mm across)
V_c = 2.386 a^3 at H_c = 2.154 a, b_c = 0.652 a, with a neck of radius 0.488 a just under the rim.
The growth phase plays the stable branch from the flat interface to V_c with the volume::

    V(u) = V_c (1 - (1 - u)^4 (1 + 4 u + 10 u^2)),   dV/dt = 60 u^2 (1 - u)^3 V_c / t_grow,

u the fraction of the growth time t_grow: the feed rate starts and ends at zero, so the drop creeps
up to its limit; near the fold (where dV/dH = 0 and V_c - V ~ (H_c - H)^2) the height closes in as
(1 - u)^2, and the shape comes to rest at V_c.

**Pinch-off (shapes IV-V).** Past V_c the neck between the rim and the bulb thins. The inviscid
capillary pinch-off law gives the neck radius at a time tau before the break (Day, Hinch & Lister
1998; Eggers 1997)::

    h_min = 0.7 (sigma tau^2 / rho)^(1/3),

so h / h_0 = (tau / tau_0)^(2/3) from the critical drop's neck radius h_0; for water on this nozzle
tau_0 is about 10 ms, which the sequence plays in slow motion over its pinch time. The neck
carries the bulb's weight by its capillary force 2 pi sigma h (Tate's law, balanced at V_c); as it
thins, the unbalanced weight accelerates the bulb: d^2(Delta)/dt^2 is proportional to 1 - h / h_0,
from rest, up to a descent ``stretch_fraction * H_c`` at the break. The neck itself lies above the
bulb, so it does not appear in the lower outline: the surface shows the bulb keeping the critical
drop's lower outline and moving down. At the break the detached drop keeps falling at its break
speed while it leaves the frame (its outline fades into the residue's with a minimum-jerk weight),
and the residue left on the nozzle, a pendant drop of volume ``residue_fraction * V_c`` from the
same family, retracts its broken thread: a cone of half-angle 18.1 deg (the thread side of the
inviscid pinch-off, Day, Hinch & Lister 1998) whose tip rises from the break point into the
residue. Only a part of the critical drop falls: the falling drop carries 0.6-0.7 of Tate's ideal
weight 2 pi r_n sigma (Harkins & Brown 1919), which leaves 0.08-0.21 V_c on a nozzle of 0.5 a (the
default residue is 0.15 V_c).

**On the surface.** The lateral scale maps the widest drop of the growth (its equator, reached just
before V_c) to a half-width ``span_mm / 2``; the vertical scale maps the deepest point of the
profile over the whole sequence (on the axis, just after the break) to ``depth_mm``: the two scales
differ, the profile is stretched to the device. The beams cannot show the drop's vertical side
wall, so within ``edge_mm`` of the drop's outer edge the outline is replaced by a minimum-jerk ramp up to
the ceiling; the edge passes over a node smoothly as the drop widens. With the defaults on the 1x8
sample (nodes at |y| = 1.14, 3.43, 5.72, 8.01 mm, nozzle radius 7.0 mm on the lateral scale):

- I: a shallow cap under the nozzle; the six inner nodes dip, the outer two stay on the ceiling;
- II: past the hemisphere the drop bulges beyond the rim and its equator passes the outer nodes;
- III: the critical drop, the widest shape, 0.70 ``depth_mm`` deep on the axis;
- IV: the same lower outline moves down as the neck thins, to ``depth_mm`` just after the break;
- V: the detached drop leaves, the outer nodes return to the ceiling and the inner six to the
  residue, a drop 0.20 ``depth_mm`` deep on the axis, whose thread's cone retracts into it.

**Time.** With D = ``duration_s``: growth over [0, g D] (g = ``grow_fraction``), the neck breaks at
g D + k (1 - g) D (k = ``break_fraction``), the detached drop leaves and the residue retracts until
D. Times before 0 give the flat ceiling, times after D hold the residue. With the defaults the
fastest node moves about 0.2 mm per frame at 30 fps, against a device that settles in < 70 ms.

References: J. F. Padday and A. R. Pitt, Phil. Trans. R. Soc. Lond. A 275, 489 (1973); S. Hartland
and R. W. Hartley, Axisymmetric Fluid-Liquid Interfaces (Elsevier, 1976); R. F. Day, E. J. Hinch and
J. R. Lister, Phys. Rev. Lett. 80, 704 (1998); J. Eggers, Rev. Mod. Phys. 69, 865 (1997);
W. D. Harkins and F. E. Brown, J. Am. Chem. Soc. 41, 499 (1919).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp
from scipy.interpolate import PchipInterpolator
from scipy.optimize import brentq, minimize_scalar, newton
from scipy.special import j0

from metatwin.control.config import number
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = [
    "DHL_CONE_HALF_ANGLE_DEG",
    "DHL_PREFACTOR",
    "DropFamily",
    "Params",
    "PendantProfile",
    "drop_family",
    "frames",
    "growth_volume",
    "neck_radius_m",
    "pendant_profile",
    "static_frame",
]

Array = NDArray[np.float64]

#: h_min = DHL_PREFACTOR (sigma tau^2 / rho)^(1/3) (Day, Hinch & Lister 1998)
DHL_PREFACTOR = 0.7
#: half-angle of the slender (thread-side) cone of the inviscid pinch-off (deg, Day, Hinch & Lister 1998)
DHL_CONE_HALF_ANGLE_DEG = 18.1
#: normalised radii at which each drop's lower outline is stored
_RHO = np.linspace(0.0, 1.0, 129)
#: largest arc-length step of the traced family in the (r_n / b, H) plane
_FAMILY_STEP = 0.05


@dataclass(frozen=True)
class Params:
    """The drip sequence's settings (``[sequence.params]`` with ``generator = "drip"``)."""

    duration_s: float = number(4.0, 0.5, 600.0, help="duration of growth, pinch-off and retraction (s)")
    grow_fraction: float = number(0.6, 0.05, 0.95, help="share of the duration the drop grows to V_c")
    break_fraction: float = number(0.4, 0.05, 0.95, help="share of the time after growth until the neck breaks")
    nozzle_radius_mm: float = number(1.35, 0.05, 20.0, help="outer radius r_n of the nozzle (physical mm)")
    capillary_length_mm: float = number(2.7, 0.1, 20.0, help="a = sqrt(sigma / (rho g)) of the liquid (mm)")
    depth_mm: float = number(3.0, 0.1, 4.0, help="deepest point of the profile on the surface (mm)")
    span_mm: float = number(20.0, 1.0, 200.0, help="width of the critical drop on the surface (mm)")
    edge_mm: float = number(1.5, 0.05, 20.0, help="width of the ramp that draws the drop's side wall (mm)")
    stretch_fraction: float = number(0.25, 0.01, 1.0, help="bulb's descent at the break (fraction of H_c)")
    residue_fraction: float = number(0.15, 0.02, 0.6, help="volume left on the nozzle (fraction of V_c)")

    def __post_init__(self) -> None:
        ratio = self.nozzle_radius_mm / self.capillary_length_mm
        if not 0.2 <= ratio <= 1.0:
            raise ConfigError(f"key 'sequence.params.nozzle_radius_mm' got {self.nozzle_radius_mm!r}: r_n / a = "
                              f"{ratio:.3g} with capillary_length_mm = {self.capillary_length_mm!r}; allowed: "
                              "0.2 <= r_n / a <= 1.0")
        if self.edge_mm >= self.span_mm / 2.0:
            raise ConfigError(f"key 'sequence.params.edge_mm' got {self.edge_mm!r}; allowed: less than "
                              f"span_mm / 2 = {self.span_mm / 2.0:.3g}")

    @property
    def nozzle_radius(self) -> float:
        """r_n in capillary lengths."""
        return self.nozzle_radius_mm / self.capillary_length_mm


# ----- the Young-Laplace profile ------------------------------------------------------------------

def _rhs(_s: float, y: Array, curvature: float) -> list[float]:
    x, z, phi, _v = y
    lateral = curvature if x < 1e-12 else math.sin(phi) / x
    return [math.cos(phi), math.sin(phi), 2.0 * curvature - z - lateral, math.pi * x * x * math.sin(phi)]


def _integrate(curvature: float, s_end: float, events: list[Any], dense: bool, rtol: float, atol: float) -> Any:
    """solve_ivp of the profile from the apex (x = z = phi = V = 0) over arc length [0, s_end] (a)."""
    return solve_ivp(_rhs, (0.0, s_end), [0.0, 0.0, 0.0, 0.0], method="DOP853", args=(curvature,),
                     events=events, rtol=rtol, atol=atol, dense_output=dense)


def _overturn(_s: float, y: Array, _c: float) -> float:
    return y[2] - math.pi


def _closing(_s: float, y: Array, _c: float) -> float:
    return y[0] - 1e-4


_overturn.terminal = True  # type: ignore[attr-defined]
_closing.terminal = True  # type: ignore[attr-defined]
_closing.direction = -1.0  # type: ignore[attr-defined]


@dataclass(frozen=True)
class PendantProfile:
    """One pendant-drop profile from the apex to its contact with the nozzle (capillary lengths).

    ``s``, ``x``, ``z``, ``phi``, ``v`` sample the arc length, radius, height above the apex,
    tangent angle (rad) and the volume below height z (a^3) from the apex to the contact.
    """

    apex_radius: float
    nozzle_radius: float
    s: Array
    x: Array
    z: Array
    phi: Array
    v: Array

    @property
    def height(self) -> float:
        """H: the contact's height above the apex (a)."""
        return float(self.z[-1])

    @property
    def volume(self) -> float:
        """V: the liquid below the nozzle plane (a^3)."""
        return float(self.v[-1])

    @property
    def contact_angle(self) -> float:
        """phi_c: the tangent's angle from the horizontal at the rim (rad)."""
        return float(self.phi[-1])


def pendant_profile(apex_radius: float, nozzle_radius: float, crossing: int = 0, n: int = 401,
                    rtol: float = 1e-10) -> PendantProfile:
    """The profile of apex radius b = ``apex_radius`` from the apex to a crossing of x = r_n.

    Lengths in capillary lengths a; ``crossing`` numbers the profile's crossings of the nozzle radius
    from the apex (0: the first, outward; 1: the first return; ...); ``n`` samples from the apex to
    that contact; ``rtol`` is the integrator's relative tolerance. Raises ``ValueError`` where the
    profile overturns (phi = pi) or closes on the axis before that crossing.
    """
    if not (apex_radius > 0.0 and nozzle_radius > 0.0):
        raise ValueError("apex_radius and nozzle_radius must be positive")

    def rim(_s: float, y: Array, _c: float) -> float:
        return y[0] - nozzle_radius

    def axis(_s: float, y: Array, _c: float) -> float:
        return y[0] - 1e-3 * min(apex_radius, nozzle_radius)

    axis.terminal = True  # type: ignore[attr-defined]
    axis.direction = -1.0  # type: ignore[attr-defined]
    scale = min(apex_radius, 1.0)
    sol = _integrate(1.0 / apex_radius, 10.0 * (1.0 + apex_radius), [rim, _overturn, axis], True, rtol,
                     1e-13 * scale)
    hits = sol.t_events[0]
    if len(hits) <= crossing:
        raise ValueError(f"the profile of b = {apex_radius:g} crosses r_n = {nozzle_radius:g} only {len(hits)} times")
    s = np.linspace(0.0, float(hits[crossing]), n)
    x, z, phi, v = sol.sol(s)
    return PendantProfile(apex_radius, nozzle_radius, s, x, z, phi, v)


def _at_height(curvature: float, height: float, dense: bool = False) -> Any:
    """Integrate the profile of apex curvature 1/b up to height z = H; None where it never gets there."""

    def top(_s: float, y: Array, _c: float) -> float:
        return y[1] - height

    top.terminal = True  # type: ignore[attr-defined]
    top.direction = 1.0  # type: ignore[attr-defined]

    def equator(_s: float, y: Array, _c: float) -> float:
        return y[2] - math.pi / 2.0

    sol = _integrate(curvature, 12.0 + 4.0 * height, [top, _overturn, equator, _closing], dense, 1e-8, 1e-11)
    if len(sol.t_events[0]) == 0:
        return None
    return sol


def _rim_miss(curvature: float, height: float, nozzle_radius: float) -> float:
    """x - r_n where the profile of apex curvature 1/b reaches height H; NaN where it does not."""
    sol = _at_height(curvature, height)
    if sol is None:
        return math.nan
    return float(sol.y_events[0][0][0]) - nozzle_radius


def _correct(point: Array, normal: Array, reach: float, nozzle_radius: float) -> tuple[float, float]:
    """The family member (r_n / b, H) on the line ``point + tau * normal``, |tau| < ``reach``.

    A secant iteration from tau = 0, then a bracket search; ``ValueError`` where neither finds one.
    """

    def miss(tau: float) -> float:
        k, h = point + tau * normal
        return _rim_miss(float(k) / nozzle_radius, float(h), nozzle_radius) if h > 0.0 else math.nan

    tau = math.nan
    try:
        tau = float(newton(miss, 0.0, x1=1e-4 * reach, tol=1e-11, maxiter=30))
    except (RuntimeError, ValueError):
        pass
    if not (math.isfinite(tau) and abs(tau) < reach):
        tau = math.nan
        f0 = miss(0.0)
        for k in range(1, 41):
            for t in (-k * reach / 40.0, k * reach / 40.0):
                ft = miss(t)
                if math.isfinite(f0) and math.isfinite(ft) and f0 * ft <= 0.0:
                    tau = float(brentq(miss, *sorted((0.0, t)), xtol=1e-13, rtol=1e-12))
                    break
            if math.isfinite(tau):
                break
    if not math.isfinite(tau):
        raise ValueError(f"no pendant drop on r_n = {nozzle_radius:g} near r_n / b = {point[0]:g}, H = {point[1]:g}")
    c, h = point + tau * normal
    return float(c), float(h)


@dataclass(frozen=True)
class _Member:
    height: float
    curvature: float
    volume: float
    contact_angle: float
    half_width: float
    neck_radius: float
    neck_height: float
    outline: Array


def _member(height: float, curvature: float, nozzle_radius: float) -> _Member:
    sol = _at_height(curvature, height, dense=True)
    if sol is None:
        raise ValueError(f"no pendant drop of height {height:g} at 1/b = {curvature:g}")
    s_c = float(sol.t_events[0][0])
    _, _, phi_c, volume = sol.y_events[0][0]
    turns = [float(t) for t in sol.t_events[2] if t < s_c]
    s_low = turns[0] if turns else s_c
    s = np.linspace(0.0, s_low, 801)
    x, z, _, _ = sol.sol(s)
    half_width = float(x[-1]) if turns else nozzle_radius
    outline = height - np.interp(_RHO * half_width, x, z)
    neck_x, neck_z = (float(v) for v in sol.sol(turns[1])[:2]) if len(turns) > 1 else (nozzle_radius, height)
    return _Member(height, curvature, float(volume), float(phi_c), half_width, neck_x, neck_z, outline)


@dataclass(frozen=True)
class DropFamily:
    """The pendant drops on one nozzle, from the flat interface to past the critical volume.

    Members are ordered by ``arc``, the continuation's arc length in the (r_n / b, H) plane (H need
    not be monotone along it). Lengths in capillary lengths a, volumes in a^3, angles in rad.
    ``half_width`` is the radius of the lower outline's outer end (the equator of a bulging drop, the
    rim for a cap); ``outline[i, j]`` is the depth below the nozzle plane of member i's lower outline
    at radius ``rho[j] * half_width[i]``; ``neck_radius`` and ``neck_height`` place the narrowest
    section above the equator (the rim where the profile has no neck below it); ``critical`` indexes
    the member of largest volume (V_c), where the stable branch ends.
    """

    nozzle_radius: float
    arc: Array
    height: Array
    apex_curvature: Array
    volume: Array
    contact_angle: Array
    half_width: Array
    neck_radius: Array
    neck_height: Array
    rho: Array
    outline: Array
    critical: int

    @property
    def critical_volume(self) -> float:
        """V_c (a^3)."""
        return float(self.volume[self.critical])

    @property
    def critical_height(self) -> float:
        """H_c (a)."""
        return float(self.height[self.critical])

    @property
    def critical_apex_radius(self) -> float:
        """b_c (a)."""
        return float(1.0 / self.apex_curvature[self.critical])


@lru_cache(maxsize=8)
def drop_family(nozzle_radius: float) -> DropFamily:
    """Trace the pendant drops on a nozzle of radius r_n (a) from the flat interface through V_c.

    The family is a curve in the plane of r_n / b and the height H, traced by pseudo-arclength
    continuation (secant predictor, corrector across the chord; steps of at most 0.05, halved where
    the corrector fails) from the flat interface, where linear theory gives H = 2 (1 - J0(r_n)) / b.
    Past the volume maximum it goes on until V has fallen by 2 %; the maximum is then refined to 1e-6
    in arc length.
    """
    r_n = float(nozzle_radius)
    step = _FAMILY_STEP
    points = [np.zeros(2)]
    tangent = np.array([1.0, 2.0 * (1.0 - float(j0(r_n))) / r_n])
    tangent /= np.linalg.norm(tangent)
    members = [_Member(0.0, 0.0, 0.0, 0.0, r_n, r_n, 0.0, np.zeros_like(_RHO))]
    arc = [0.0]
    best = 0
    while True:
        try:
            k, h = _correct(points[-1] + step * tangent, np.array([-tangent[1], tangent[0]]), step, r_n)
        except ValueError:
            if step < 1e-4:
                raise
            step /= 2.0
            continue
        new = np.array([k, h])
        chord = new - points[-1]
        tangent = chord / np.linalg.norm(chord)
        points.append(new)
        arc.append(arc[-1] + float(np.linalg.norm(chord)))
        members.append(_member(h, k / r_n, r_n))
        step = min(_FAMILY_STEP, 1.5 * step)
        if members[-1].volume > members[best].volume:
            best = len(members) - 1
        if best < len(members) - 1 and members[-1].volume < 0.98 * members[best].volume:
            break
        if len(members) > 400:
            raise ValueError(f"no volume maximum found for r_n = {r_n:g}")
    lo, hi = arc[best - 1], arc[best + 1]
    normal = points[best + 1] - points[best - 1]
    normal = np.array([-normal[1], normal[0]]) / np.linalg.norm(normal)
    knots = np.array(arc[best - 1: best + 2])
    path = np.array(points[best - 1: best + 2])

    def point_at(sigma: float) -> tuple[float, float]:
        guess = np.array([np.interp(sigma, knots, path[:, 0]), np.interp(sigma, knots, path[:, 1])])
        return _correct(guess, normal, step, r_n)

    def minus_volume(sigma: float) -> float:
        k, h = point_at(sigma)
        sol = _at_height(k / r_n, h)
        return -float(sol.y_events[0][0][3]) if sol is not None else math.inf

    res = minimize_scalar(minus_volume, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    sigma_c = float(res.x)
    k_c, h_c = point_at(sigma_c)
    c_c = k_c / r_n
    keep = [k for k in range(len(members)) if abs(arc[k] - sigma_c) > 0.35 * step]
    order = sorted([*keep, -1], key=lambda k: arc[k] if k >= 0 else sigma_c)
    crit = _member(h_c, c_c, r_n)
    rows = [members[k] if k >= 0 else crit for k in order]
    sigmas = np.array([arc[k] if k >= 0 else sigma_c for k in order])

    def column(name: str) -> Array:
        return np.array([getattr(m, name) for m in rows], dtype=float)

    return DropFamily(r_n, sigmas, column("height"), column("curvature"), column("volume"),
                      column("contact_angle"), column("half_width"), column("neck_radius"), column("neck_height"),
                      _RHO.copy(), np.array([m.outline for m in rows]), order.index(-1))


# ----- the sequence ------------------------------------------------------------------------------------

def neck_radius_m(tau_s: NDArray[np.float64] | float, surface_tension_n_m: float,
                  density_kg_m3: float) -> NDArray[np.float64]:
    """h_min = 0.7 (sigma tau^2 / rho)^(1/3) (m) at ``tau_s`` (s) before an inviscid pinch-off."""
    tau = np.clip(np.asarray(tau_s, dtype=float), 0.0, None)
    return DHL_PREFACTOR * (surface_tension_n_m * tau**2 / density_kg_m3) ** (1.0 / 3.0)


def _smoothstep(u: Array) -> Array:
    """The minimum-jerk ramp 10 u^3 - 15 u^4 + 6 u^5 of u clipped to [0, 1]."""
    x = np.clip(u, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


#: d(descent)/du at the break, in units of the descent at the break (see :func:`_descent`)
_DESCENT_RATE = 3.2


def _descent(u: Array) -> Array:
    """The bulb's descent over its value at the break, u = elapsed / pinch time in [0, 1].

    d^2 Delta / du^2 is proportional to 1 - h / h_0 = 1 - (1 - u)^(2/3) (the neck's hold lost), from
    rest: Delta = 8 (u^2 / 2 - 3 u / 5 + 9/40 (1 - (1 - u)^(8/3))), 1 at the break, rate 3.2 there.
    """
    x = np.clip(u, 0.0, 1.0)
    return 8.0 * (x**2 / 2.0 - 0.6 * x + 0.225 * (1.0 - (1.0 - x) ** (8.0 / 3.0)))


@dataclass(frozen=True)
class _Scene:
    """A family's stable branch, the times and the scales of one ``Params``."""

    family: DropFamily
    by_arc: PchipInterpolator  # arc -> (half_width, outline...) of the stable members
    arc_of_q: PchipInterpolator  # sqrt(V_c - V) -> arc on the stable branch
    t_grow: float
    t_break: float
    t_end: float
    descent: float  # bulb descent at the break (a)
    break_depth: float  # depth of the break point below the nozzle plane (a)
    residue: Array  # (half_width, outline...) of the residue
    scale_y: float  # surface mm per capillary length, laterally
    edge: float  # ramp width (a)
    scale_z: float  # surface mm per capillary length, vertically


def _stable(family: DropFamily) -> tuple[Array, Array, Array]:
    """Arc lengths, volumes and (half_width, outline...) rows of the members up to V_c."""
    n = family.critical + 1
    data = np.column_stack([family.half_width[:n], family.outline[:n]])
    return family.arc[:n], family.volume[:n], data


def _state_at_volume(scene: _Scene, volume: Array) -> Array:
    """(N, 1 + len(rho)) rows (half_width, outline...) of the stable drops of ``volume`` (a^3)."""
    v_c = scene.family.critical_volume
    q = np.sqrt(np.clip(v_c - np.asarray(volume, dtype=float), 0.0, None))
    return np.atleast_2d(scene.by_arc(scene.arc_of_q(q)))


def _display(state: Array, r: Array, edge: float, shift: Array | float = 0.0) -> Array:
    """Displayed depth (a) at radii ``r`` (a) of drops ``state`` (N, 1 + len(rho)), lowered by ``shift``.

    Inside ``half_width - edge`` the depth is the lower outline's; from there to the edge a
    minimum-jerk ramp rises to the ceiling; outside it is 0.
    """
    half = state[:, :1]
    outline = state[:, 1:] + np.reshape(np.asarray(shift, dtype=float), (-1, 1))
    inner = np.clip(half - edge, 0.0, None)
    rho_r = np.clip(r[None, :] / half, 0.0, 1.0)
    rho_w = np.clip(inner / half, 0.0, 1.0)
    depth = np.array([np.interp(rr, _RHO, od) for rr, od in zip(rho_r, outline, strict=True)])
    wall = np.array([np.interp(rw, _RHO, od) for rw, od in zip(rho_w, outline, strict=True)])  # (N, 1)
    ramp = _smoothstep((half - r[None, :]) / np.clip(half - inner, 1e-12, None))
    out = np.where(r[None, :] <= inner, depth, wall * ramp)
    return np.where(r[None, :] < half, out, 0.0)


def _residue_display(scene: _Scene, r: Array, weight: Array) -> Array:
    """The residue with its thread's cone retracting: tip from the break point (weight 0) into the residue."""
    cap = _display(scene.residue[None, :], r, scene.edge)[0]
    apex = float(scene.residue[1])
    tip = apex + (scene.break_depth - apex) * (1.0 - weight)
    cone = tip[:, None] - r[None, :] / math.tan(math.radians(DHL_CONE_HALF_ANGLE_DEG))
    return np.maximum(cap[None, :], cone)


def _depth(scene: _Scene, t: Array, r: Array) -> Array:
    """Displayed depth (a, >= 0) at times ``t`` (s) and radii ``r`` (a), before the vertical scale."""
    fam = scene.family
    out = np.zeros((len(t), len(r)))
    grow = (t > 0.0) & (t <= scene.t_grow)
    if np.any(grow):
        state = _state_at_volume(scene, _growth_volume(t[grow], scene))
        out[grow] = _display(state, r, scene.edge)
    crit = np.concatenate([[fam.half_width[fam.critical]], fam.outline[fam.critical]])[None, :]
    pinch = (t > scene.t_grow) & (t <= scene.t_break)
    if np.any(pinch):
        delta = _descent((t[pinch] - scene.t_grow) / (scene.t_break - scene.t_grow))
        out[pinch] = np.vstack([_display(crit, r, scene.edge, scene.descent * d) for d in delta])
    post = (t > scene.t_break) & (t < scene.t_end)
    if np.any(post):
        speed = _DESCENT_RATE * scene.descent / (scene.t_break - scene.t_grow)
        shift = scene.descent + speed * (t[post] - scene.t_break)
        weight = _smoothstep((t[post] - scene.t_break) / (scene.t_end - scene.t_break))
        falling = np.vstack([_display(crit, r, scene.edge, d) for d in shift])
        out[post] = (1.0 - weight[:, None]) * falling + weight[:, None] * _residue_display(scene, r, weight)
    done = t >= scene.t_end
    if np.any(done):
        out[done] = _display(scene.residue[None, :], r, scene.edge)[0]
    return out


def _growth_volume(times_s: Array, scene: _Scene) -> Array:
    """The drop's volume (a^3) during the growth at ``times_s`` (s): V_c (1 - (1 - u)^4 (1 + 4 u + 10 u^2))."""
    u = np.clip(np.asarray(times_s, dtype=float) / scene.t_grow, 0.0, 1.0)
    return scene.family.critical_volume * (1.0 - (1.0 - u) ** 4 * (1.0 + 4.0 * u + 10.0 * u**2))


@lru_cache(maxsize=16)
def _scene(params: Params) -> _Scene:
    """The family, the phase times and the two scales of ``params`` (the scales set as the module says)."""
    family = drop_family(params.nozzle_radius)
    arcs, volumes, data = _stable(family)
    by_arc = PchipInterpolator(arcs, data, axis=0)
    q = np.sqrt(np.clip(family.critical_volume - volumes, 0.0, None))
    arc_of_q = PchipInterpolator(q[::-1], arcs[::-1])
    t_end = params.duration_s
    t_grow = params.grow_fraction * t_end
    t_break = t_grow + params.break_fraction * (t_end - t_grow)
    h_c = family.critical_height
    descent = params.stretch_fraction * h_c
    crit = family.critical
    neck_depth = h_c - float(family.neck_height[crit])
    scale_y = params.span_mm / 2.0 / float(np.max(family.half_width[: crit + 1]))
    scene = _Scene(family, by_arc, arc_of_q, t_grow, t_break, t_end, descent, neck_depth + descent,
                   np.zeros(1 + len(_RHO)), scale_y, params.edge_mm / scale_y, 1.0)
    residue = _state_at_volume(scene, np.array([params.residue_fraction * family.critical_volume]))[0]
    scene = dataclasses.replace(scene, residue=residue)
    deepest = float(np.max(_depth(scene, np.linspace(0.0, t_end, 4001), np.zeros(1))))
    return dataclasses.replace(scene, scale_z=params.depth_mm / deepest)


def growth_volume(times_s: NDArray[np.float64], params: Params) -> NDArray[np.float64]:
    """The pendant drop's volume (a^3) at ``times_s`` (s) during growth; V_c from the growth's end on."""
    return _growth_volume(np.asarray(times_s, dtype=float), _scene(params))


def _radii(sample: Sample, scene: _Scene) -> Array:
    """The nodes' distances |y| from the nozzle's axis, in capillary lengths of the scaled profile."""
    return np.abs(np.asarray(sample.node_xy_mm, dtype=float)[:, 1]) / scene.scale_y


def static_frame(sample: Sample, volume: float, params: Params) -> NDArray[np.float64]:
    """(K,) node displacements (mm) of the static pendant drop of ``volume`` (a^3, up to V_c) on the surface."""
    scene = _scene(params)
    state = _state_at_volume(scene, np.array([min(float(volume), scene.family.critical_volume)]))
    return -scene.scale_z * _display(state, _radii(sample, scene), scene.edge)[0]


def frames(sample: Sample, times_s: NDArray[np.float64], params: Params) -> NDArray[np.float64]:
    """(T, K) node displacements (mm, negative: the drop hangs below the surface) at ``times_s`` (s).

    Nodes in ``sample.node_names`` order; a node's lateral distance from the nozzle's axis is
    ``|y|`` of ``sample.node_xy_mm``.
    """
    scene = _scene(params)
    t = np.asarray(times_s, dtype=float).reshape(-1)
    return -scene.scale_z * _depth(scene, t, _radii(sample, scene))
