"""Finding node markers in one grayscale image: blobs (reference), template search, sub-pixel centre.

All positions are (x, y) pixels, OpenCV convention (origin at the centre of the top-left pixel).
Pure functions of arrays; no file or camera I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import MetatwinError

Gray = NDArray[np.float32]


class Centre(NamedTuple):
    """A refined disc centre (x, y) px and its ``mass``: the sum of the centroid's weights (grey
    levels x px²), which shrinks when part of the disc is hidden."""

    x: float
    y: float
    mass: float


@dataclass(frozen=True)
class Blob:
    """A bright marker candidate: centre (x, y) px, area (px²), centroid mass (see :class:`Centre`)."""

    xy: tuple[float, float]
    area_px: float
    mass: float = 0.0

    @property
    def radius_px(self) -> float:
        return float(np.sqrt(self.area_px / np.pi))


def to_gray(img: NDArray[np.uint8]) -> Gray:
    """(H, W, 3) RGB or (H, W) uint8 -> (H, W) float32 luminance in [0, 255]."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return g.astype(np.float32)


def find_blobs(gray: Gray, count: int, view: str) -> list[Blob]:
    """The ``count`` node markers of an image: bright compact discs on dark pads (reference frames).

    The smoothed image is thresholded at a few levels between its background (median) and its
    bright end (99.95th percentile), 50% first. At each level a connected component is a marker
    when it is compact and its surround (a ring from 1.35 to 1.9 radii) stays below the level:
    that rejects the device's bright rods, highlights and noise. The first level that gives
    ``count`` markers of similar size, with no further one of that size, wins; each centre is
    refined with :func:`refine_centre`. Raises :class:`MetatwinError` saying what was found.
    """
    smooth = np.asarray(cv2.GaussianBlur(gray, (0, 0), 1.0), np.float32)
    bg, top = (float(v) for v in np.percentile(smooth, (50.0, 99.95)))
    if top - bg < 10.0:
        raise MetatwinError(f"reference {view} view: no contrast (background {bg:.0f}, brightest {top:.0f} of 255)")
    best: tuple[int, str] = (-1, "")
    for frac in (0.5, 0.35, 0.65, 0.25, 0.8):
        thr = bg + frac * (top - bg)
        blobs = _marker_components(smooth, thr)
        verdict = _select(blobs, count)
        if isinstance(verdict, list):
            out = []
            for b in verdict:
                c = refine_centre(gray, b.xy, b.radius_px)
                if c is None:
                    break
                out.append(Blob((c.x, c.y), b.area_px, c.mass))
            if len(out) == count:
                return out
            verdict = f"a marker at {b.xy[0]:.0f},{b.xy[1]:.0f} px has no clear centre"
        if best[0] < 0 or abs(len(blobs) - count) < abs(best[0] - count):
            best = (len(blobs), verdict)
    raise MetatwinError(f"reference {view} view: expected {count} node markers, {best[1]}; clutter, occlusion "
                        "or markers outside the view?")


def _marker_components(smooth: Gray, thr: float) -> list[Blob]:
    """Compact components above ``thr`` whose surround stays below it (centroid, area)."""
    mask = (smooth > np.float32(thr)).astype(np.uint8)
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    h, w = smooth.shape
    out = []
    for i in range(1, n):
        _, _, bw, bh, area = (int(v) for v in stats[i])
        if area < 6 or bw > 2 * bh or bh > 2 * bw or area < 0.5 * bw * bh:
            continue
        r = float(np.sqrt(area / np.pi))
        cx, cy = float(cents[i][0]), float(cents[i][1])
        r_in, r_out = 1.35 * r + 1.0, 1.9 * r + 1.0
        x0, x1 = int(cx - r_out), int(np.ceil(cx + r_out)) + 1
        y0, y1 = int(cy - r_out), int(np.ceil(cy + r_out)) + 1
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1]
        d2 = (xs - cx) ** 2 + (ys - cy) ** 2
        ring = smooth[y0:y1, x0:x1][(d2 >= r_in**2) & (d2 <= r_out**2)]
        if ring.size and float(np.percentile(ring, 95)) < thr:
            out.append(Blob((cx, cy), float(area)))
    return out


def _select(blobs: list[Blob], count: int) -> list[Blob] | str:
    """The ``count`` largest blobs if they are of one size and the next is clearly smaller, else why not."""
    if len(blobs) < count:
        return f"found {len(blobs)}"
    ranked = sorted(blobs, key=lambda b: -b.area_px)
    areas = np.array([b.area_px for b in ranked])
    median = float(np.median(areas[:count]))
    if areas[0] > 2.5 * median or areas[count - 1] < 0.4 * median:
        return f"found {count} of unequal sizes ({areas[count - 1]:.0f} to {areas[0]:.0f} px²)"
    if len(areas) > count and areas[count] > 0.4 * median:
        return f"found {len(areas)} of marker size ({areas[count]:.0f} px² vs median {median:.0f})"
    return ranked[:count]


def order_grid(points: NDArray[np.float64], n_rows: int, n_cols: int, view: str) -> NDArray[np.int64]:
    """Indices that put (K, 2) image points into node order: row 0 at the image bottom (sample
    -y), column 0 at the left (sample -x). Raises if the points do not form an n_rows x n_cols
    grid (checked by a homography fit to the ideal grid)."""
    k = n_rows * n_cols
    if len(points) != k:
        raise MetatwinError(f"reference {view} view: {len(points)} markers for a {n_rows}x{n_cols} grid")
    by_y = np.argsort(-points[:, 1], kind="stable")
    order: list[int] = []
    for r in range(n_rows):
        row = by_y[r * n_cols : (r + 1) * n_cols]
        order.extend(row[np.argsort(points[row, 0], kind="stable")])
    idx = np.array(order, dtype=np.int64)
    if n_rows >= 2 and n_cols >= 2:
        ideal = np.array([(c, -r) for r in range(n_rows) for c in range(n_cols)], dtype=np.float64)
        h, _ = cv2.findHomography(ideal, points[idx], 0)
        proj = cv2.perspectiveTransform(ideal.reshape(-1, 1, 2), h).reshape(-1, 2)
        pitch = np.median(np.linalg.norm(np.diff(points[idx].reshape(n_rows, n_cols, 2), axis=1), axis=2))
        worst = float(np.max(np.linalg.norm(proj - points[idx], axis=1)))
        if worst > 0.15 * pitch:
            raise MetatwinError(
                f"reference {view} view: markers do not form a {n_rows}x{n_cols} grid "
                f"(worst misfit {worst:.1f} px, pitch {pitch:.1f} px); is the camera rotated?"
            )
    return idx


def refine_centre(
    gray: Gray, xy: tuple[float, float], radius_px: float, iterations: int = 4
) -> Centre | None:
    """Sub-pixel centre of the bright disc near ``xy``: intensity-weighted centroid in a circle of
    1.5 radii + 1.5 px around the current estimate, recentred ``iterations`` times.

    Weights are the intensity above a floor 10% of the way from the first window's dark level
    (10th percentile) to its bright level (90th), so edge pixels count in proportion to their
    brightness (no thresholding, which would lock the estimate to the pixel grid) while the dark
    pad's noise is left out. Returns None if the window leaves the image, holds no contrast (a
    bright level less than 10 grey levels above the dark one), or the estimate runs off.
    """
    h, w = gray.shape
    rw = 1.5 * radius_px + 1.5
    half = int(np.ceil(rw)) + 1
    side = 2 * half + 1
    cx, cy = float(xy[0]), float(xy[1])
    x_start, y_start = cx, cy
    floor = None
    total = 0.0
    for _ in range(iterations):
        x0, y0 = round(cx) - half, round(cy) - half
        if x0 < 0 or y0 < 0 or x0 + side > w or y0 + side > h:
            return None
        patch = gray[y0 : y0 + side, x0 : x0 + side]
        xs = np.arange(x0, x0 + side, dtype=np.float64) - cx
        ys = np.arange(y0, y0 + side, dtype=np.float64) - cy
        inside = (xs[None, :] ** 2 + ys[:, None] ** 2) <= rw * rw
        if floor is None:  # the levels of the first window serve all iterations
            vals = patch[inside]
            k10, k90 = int(0.1 * (vals.size - 1)), int(0.9 * (vals.size - 1))
            part = np.partition(vals, (k10, k90))
            lo, hi = float(part[k10]), float(part[k90])
            if hi - lo < 10.0:
                return None
            floor = np.float32(lo + 0.1 * (hi - lo))
        wgt = np.where(inside, np.maximum(patch - floor, np.float32(0.0)), np.float32(0.0))
        total = float(wgt.sum())
        if total <= 0:
            return None
        cx += float(wgt.sum(axis=0) @ xs) / total
        cy += float(wgt.sum(axis=1) @ ys) / total
        if np.hypot(cx - x_start, cy - y_start) > 2.0 * radius_px + 2.0:
            return None
    return Centre(cx, cy, total)


def cut_template(gray: Gray, xy: tuple[float, float], radius_px: float) -> Gray:
    """The (2t+1, 2t+1) patch around a marker (t = 1.8 r + 2): disc plus part of its dark ring."""
    t = int(np.ceil(1.8 * radius_px)) + 2
    x, y = round(xy[0]), round(xy[1])
    return np.ascontiguousarray(gray[y - t : y + t + 1, x - t : x + t + 1])


@dataclass(frozen=True)
class Candidate:
    """A template match: sub-pixel centre ``xy`` (px), its NCC ``score`` and centroid ``mass``."""

    xy: tuple[float, float]
    score: float
    mass: float = 0.0


def search_segment(
    gray: Gray,
    template: Gray,
    p0: NDArray[np.float64],
    p1: NDArray[np.float64],
    allowance_px: float,
    radius_px: float,
    min_score: float,
    max_candidates: int = 4,
) -> tuple[list[Candidate], float]:
    """Markers whose centre lies within ``allowance_px`` of segment p0-p1 (each (2,) px).

    Normalised cross-correlation (``cv2.matchTemplate``) over the segment's neighbourhood; local
    maxima above ``min_score``, at least two radii apart, best first (at most ``max_candidates``),
    each refined with :func:`refine_centre`. Returns the candidates and the best score seen.
    """
    h, w = gray.shape
    t = template.shape[0] // 2
    lo = np.floor(np.minimum(p0, p1) - allowance_px - t).astype(int)
    hi = np.ceil(np.maximum(p0, p1) + allowance_px + t).astype(int)
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]) + 1, w), min(int(hi[1]) + 1, h)
    if x1 - x0 <= 2 * t + 1 or y1 - y0 <= 2 * t + 1:
        return [], 0.0
    score = cv2.matchTemplate(gray[y0:y1, x0:x1], template, cv2.TM_CCOEFF_NORMED)
    best = float(score.max())
    size = max(3, int(2 * radius_px) | 1)
    peaks = (score >= cv2.dilate(score, np.ones((size, size), np.uint8))) & (score >= min_score)
    ys, xs = np.nonzero(peaks)
    raw = []
    for py, px in zip(ys, xs, strict=True):
        centre = np.array([x0 + px + t, y0 + py + t], dtype=float)
        if _distance_to_segment(centre, p0, p1) <= allowance_px:
            raw.append((float(score[py, px]), centre))
    raw.sort(key=lambda c: -c[0])
    out: list[Candidate] = []
    for sc, centre in raw:
        if len(out) == max_candidates:
            break
        c = refine_centre(gray, (float(centre[0]), float(centre[1])), radius_px)
        if c is None or any(np.hypot(c.x - o.xy[0], c.y - o.xy[1]) < 2 * radius_px for o in out):
            continue
        out.append(Candidate((c.x, c.y), sc, c.mass))
    return out, best


def _distance_to_segment(p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))
