"""Laser spots in an image of the screen: one centroid per colour (OpenCV).

Each laser lights the paper in its own colour channel (red, green or blue). A spot's weight map is
its channel minus a channel no laser uses (white paper is grey: equal in every channel, so the
difference is ~0 there; where two spots overlap each adds only to its own channel, so one spot's
weights do not see the other). In that map the spot is the connected region above a threshold
(``SIGMAS`` noise sigmas and ``PEAK_FRACTION`` of the peak above the paper) with the largest sum;
its centre is the weighted centroid of the weights above ``FLOOR_FRACTION`` of the way from the
paper to the peak, in a window of 2.5 spot radii, re-centred ``RECENTRE`` times. No threshold cuts
through the spot's edge, so the centroid is sub-pixel and unbiased for a symmetric spot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

__all__ = ["CHANNELS", "Spot", "detect_spots", "reference_channel"]

CHANNELS = {"red": 0, "green": 1, "blue": 2}
SIGMAS = 6.0
PEAK_FRACTION = 0.25
FLOOR_FRACTION = 0.1
RECENTRE = 3
MIN_AREA_PX = 3


@dataclass(frozen=True)
class Spot:
    """One colour's spot: centre (2,) px (x right, y down; NaN when not found), area (px), peak
    weight (grey levels above the paper) and why it is missing (``""`` when found)."""

    color: str
    centre_px: NDArray[np.float64]
    area_px: int
    peak: float
    reason: str = ""

    @property
    def found(self) -> bool:
        return not self.reason


def reference_channel(colors: Sequence[str]) -> int:
    """The channel no laser uses (the paper's own level in the spots' weight maps)."""
    used = {CHANNELS[c] for c in colors}
    free = [ch for ch in range(3) if ch not in used]
    if not free:
        raise ConfigError(f"spots: lasers of every colour ({', '.join(colors)}) leave no reference channel")
    return free[0]


def _centroid(w: NDArray[np.float64], centre: NDArray[np.float64], radius: float, floor: float) -> NDArray[np.float64]:
    h, wd = w.shape
    c = centre.copy()
    for _ in range(RECENTRE):
        r = max(2.5 * radius, 3.0)
        x0, x1 = max(int(np.floor(c[0] - r)), 0), min(int(np.ceil(c[0] + r)) + 1, wd)
        y0, y1 = max(int(np.floor(c[1] - r)), 0), min(int(np.ceil(c[1] + r)) + 1, h)
        patch = np.clip(w[y0:y1, x0:x1] - floor, 0.0, None)
        ys, xs = np.mgrid[y0:y1, x0:x1]
        inside = (xs - c[0]) ** 2 + (ys - c[1]) ** 2 <= r * r
        wt = patch * inside
        total = float(wt.sum())
        if total <= 0:
            break
        c = np.array([float((wt * xs).sum()) / total, float((wt * ys).sum()) / total])
    return c


def detect_spots(image: NDArray[np.uint8], colors: Sequence[str], roi: NDArray[np.bool_] | None = None) -> list[Spot]:
    """The spot of each colour in ``colors`` in an RGB image (H, W, 3) uint8 (see the module doc);
    ``roi`` (H, W): where the screen is in the image (spots are looked for there only)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ConfigError(f"spots: expected an (H, W, 3) RGB image, got shape {img.shape}")
    inside = np.ones(img.shape[:2], dtype=bool) if roi is None else np.asarray(roi, dtype=bool)
    if inside.shape != img.shape[:2] or not inside.any():
        raise ConfigError(f"spots: the screen's region must be a non-empty (H, W) mask, got shape {inside.shape}")
    ref = img[..., reference_channel(colors)].astype(np.float64)
    out = []
    for color in colors:
        if color not in CHANNELS:
            raise ConfigError(f"spots: colour must be one of {', '.join(CHANNELS)}, got {color!r}")
        w = img[..., CHANNELS[color]].astype(np.float64) - ref
        paper = float(np.median(w[inside]))
        sigma = 1.4826 * float(np.median(np.abs(w[inside] - paper))) + 1e-9
        w = np.where(inside, w - paper, 0.0)
        peak = float(w.max())
        thr = max(SIGMAS * sigma, PEAK_FRACTION * peak)
        if peak <= SIGMAS * sigma:
            out.append(Spot(color, np.full(2, np.nan), 0, peak, "no spot above the noise"))
            continue
        n, labels, stats, _ = cv2.connectedComponentsWithStats((w > thr).astype(np.uint8), connectivity=8)
        if n < 2:
            out.append(Spot(color, np.full(2, np.nan), 0, peak, "no spot above the noise"))
            continue
        sums = np.bincount(labels.ravel(), weights=np.clip(w, 0, None).ravel(), minlength=n)
        sums[0] = -1.0
        best = int(np.argmax(sums))
        area = int(stats[best, cv2.CC_STAT_AREA])
        if area < MIN_AREA_PX:
            out.append(Spot(color, np.full(2, np.nan), area, peak, f"spot of {area} px only"))
            continue
        ys, xs = np.nonzero(labels == best)
        wt = np.clip(w[ys, xs], 0, None)
        start = np.array([float((wt * xs).sum() / wt.sum()), float((wt * ys).sum() / wt.sum())])
        radius = float(np.sqrt(area / np.pi))
        spot_peak = float(w[ys, xs].max())
        centre = _centroid(w, start, radius, FLOOR_FRACTION * spot_peak)
        out.append(Spot(color, centre, area, spot_peak))
    return out
