"""Serpentine centre lines (pure geometry, mm).

A segment's centre line is built by a turtle from straight pieces and circular arcs, then
resampled to a polyline with a requested edge length. The local frame has the chord along +s
(from the segment's start to its end) and the lateral direction +t (chord rotated +90 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Beam, SerpentineSpec


@dataclass(frozen=True)
class Centerline:
    """A dense polyline in the local (s, t) frame: ``points`` (P, 2) mm, exact ``length_mm``."""

    points: NDArray[np.float64]
    length_mm: float


def _arc(center: NDArray[np.float64], r: float, a0: float, sweep: float, n: int) -> NDArray[np.float64]:
    ang = a0 + sweep * np.linspace(0.0, 1.0, n + 1)[1:]
    return center + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def serpentine_centerline(spec: SerpentineSpec, chord_mm: float, arc_pts: int = 24) -> Centerline:
    """Dense centre line of one segment of chord ``chord_mm`` (mm) in its local (s, t) frame.

    Layout: lead, quarter turn, ``n_turns`` alternating semicircles joined by legs, quarter turn,
    lead. The leg tips follow ``min(width/2, slope * distance to the nearer segment end)``.
    Zero turns gives a straight segment.
    """
    r, n = spec.turn_radius_mm, spec.n_turns
    if n == 0:
        return Centerline(np.array([[0.0, 0.0], [chord_mm, 0.0]]), chord_mm)
    span = 2.0 * r * (n + 1)
    lead = (chord_mm - span) / 2.0
    if lead < spec.lead_mm - 1e-9:
        raise ConfigError(
            f"serpentine: {n} turns of radius {r} mm need {span + 2 * spec.lead_mm:.3f} mm of chord, "
            f"the segment has {chord_mm:.3f} mm; lower serpentine.n_turns or serpentine.turn_radius_mm"
        )
    # x positions of the legs (n + 1 legs) and heights of the turn apices
    leg_s = lead + r + 2.0 * r * np.arange(n + 1)
    turn_s = leg_s[:-1] + r  # centres of the semicircles
    half = spec.width_mm / 2.0

    def reach(s: float) -> float:
        return min(half, spec.envelope_slope * min(s, chord_mm - s))

    # each semicircle k has centre at height +-h_k (apex at h_k + r); sign alternates, first up
    heights = np.array([max(reach(s) - r, r) for s in turn_s])
    pts: list[NDArray[np.float64]] = [np.array([[0.0, 0.0], [lead, 0.0]])]
    # quarter turn from heading +s to heading +t (or -t), centre (lead, +-r)
    sign = 1.0
    pts.append(_arc(np.array([lead, sign * r]), r, -math.pi / 2 * sign, math.pi / 2 * sign, arc_pts // 2))
    for k in range(n):
        sign = 1.0 if k % 2 == 0 else -1.0
        c = np.array([turn_s[k], sign * heights[k]])
        start = np.array([leg_s[k], sign * heights[k]])
        pts.append(start[None, :])  # straight leg up to the turn
        # semicircle over the top (sign +) turning clockwise, or under the bottom turning ccw
        pts.append(_arc(c, r, math.pi if sign > 0 else -math.pi, -math.pi * sign, arc_pts))
    # last leg back to height +-r, then a quarter turn onto the chord heading +s
    sign = -1.0 if n % 2 == 1 else 1.0  # direction of the last leg: down after an odd count
    end_leg = np.array([leg_s[-1], -sign * r])
    pts.append(end_leg[None, :])
    ctr = np.array([leg_s[-1] + r, -sign * r])
    a0 = math.pi
    pts.append(_arc(ctr, r, a0, -(math.pi / 2) * sign, arc_pts // 2))
    pts.append(np.array([[chord_mm, 0.0]]))
    poly = np.concatenate(pts, axis=0)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-12])
    poly = poly[keep]
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
    return Centerline(poly, length)


def resample(line: Centerline, edge_mm: float) -> NDArray[np.float64]:
    """Resample a centre line to (n+1, 2) points of equal arc-length spacing close to ``edge_mm``."""
    seg = np.linalg.norm(np.diff(line.points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, round(cum[-1] / edge_mm))
    targets = np.linspace(0.0, cum[-1], n + 1)
    return np.stack([np.interp(targets, cum, line.points[:, i]) for i in range(2)], axis=1)


def to_sample_frame(beam: Beam, local: NDArray[np.float64]) -> NDArray[np.float64]:
    """Map local (s, t) points of ``beam`` to sample-frame (x, y) mm."""
    a, b = np.asarray(beam.a_mm), np.asarray(beam.b_mm)
    d = b - a
    chord = float(np.linalg.norm(d))
    e_s = d / chord
    e_t = np.array([-e_s[1], e_s[0]])
    return a + local[:, :1] * e_s + local[:, 1:2] * e_t


def beam_length_mm(beam: Beam) -> float:
    return float(np.linalg.norm(np.subtract(beam.b_mm, beam.a_mm)))
