"""Finding node markers in one grayscale image: blobs (reference), template search, sub-pixel centre.

All positions are (x, y) pixels, OpenCV convention (origin at the centre of the top-left pixel).
Pure functions of arrays; no file or camera I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from control.errors import MetatwinError

Gray = NDArray[np.float32]


@dataclass(frozen=True)
class Blob:
    """A bright marker candidate: centre (x, y) px, area (px²)."""

    xy: tuple[float, float]
    area_px: float

    @property
    def radius_px(self) -> float:
        return float(np.sqrt(self.area_px / np.pi))


def to_gray(img: NDArray[np.uint8]) -> Gray:
    """(H, W, 3) RGB or (H, W) uint8 -> (H, W) float32 luminance in [0, 255]."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return g.astype(np.float32)


def find_blobs(gray: Gray, count: int, view: str) -> list[Blob]:
    """The ``count`` bright, compact blobs of an image (the markers of a reference frame).

    Otsu threshold of the smoothed image, connected components, the ``count`` largest compact ones.
    Raises :class:`MetatwinError` if fewer are found or the next one is marker-sized (ambiguous).
    """
    smooth = cv2.GaussianBlur(gray, (0, 0), 1.0)
    u8 = np.clip(smooth, 0, 255).astype(np.uint8)
    _, mask = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    blobs: list[tuple[float, int]] = []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < 6 or w > 3 * h or h > 3 * w or area < 0.45 * w * h:
            continue
        blobs.append((float(area), i))
    blobs.sort(reverse=True)
    if len(blobs) < count:
        raise MetatwinError(f"reference {view} view: found {len(blobs)} marker blobs, expected {count}")
    areas = np.array([a for a, _ in blobs])
    median = float(np.median(areas[:count]))
    if areas[count - 1] < 0.4 * median or (len(areas) > count and areas[count] > 0.4 * median):
        raise MetatwinError(
            f"reference {view} view: marker blobs are ambiguous (areas {areas[count - 1]:.0f} and "
            f"{areas[min(count, len(areas) - 1)]:.0f} px² vs median {median:.0f}); clutter or occlusion?"
        )
    out = []
    for area, i in blobs[:count]:
        x, y, w, h, _ = (int(v) for v in stats[i])
        guess = (x + (w - 1) / 2.0, y + (h - 1) / 2.0)
        r = np.sqrt(area / np.pi)
        xy = refine_centre(gray, guess, r)
        if xy is None:
            raise MetatwinError(f"reference {view} view: marker blob at {guess[0]:.0f},{guess[1]:.0f} px has no clear centre")
        out.append(Blob(xy, area))
    return out


def order_grid(points: NDArray[np.float64], n_rows: int, n_cols: int, view: str) -> NDArray[np.int64]:
    """Indices that put (K, 2) image points into node order: row 0 at the image bottom (sample
    -y), column 0 at the left (sample -x). Raises if the points do not form an n_rows x n_cols
    grid (checked by a homography fit to the ideal grid)."""
    k = n_rows * n_cols
    if len(points) != k:
        raise MetatwinError(f"reference {view} view: {len(points)} markers for a {n_rows}x{n_cols} grid")
    by_y = np.argsort(-points[:, 1], kind="stable")
    order = []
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


def refine_centre(gray: Gray, xy: tuple[float, float], radius_px: float, iterations: int = 3) -> tuple[float, float] | None:
    """Sub-pixel centre of the bright disc near ``xy``: centroid of intensity above the midpoint
    between the window's dark level (20th percentile) and bright level (95th), recentred
    ``iterations`` times. Returns None if the window leaves the image or holds no contrast."""
    h, w = gray.shape
    half = int(np.ceil(1.6 * radius_px)) + 2
    cx, cy = xy
    for _ in range(iterations):
        x0, y0 = round(cx) - half, round(cy) - half
        if x0 < 0 or y0 < 0 or x0 + 2 * half + 1 > w or y0 + 2 * half + 1 > h:
            return None
        patch = gray[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1]
        lo, hi = np.percentile(patch, (20, 95))
        if hi - lo < 10.0:
            return None
        wgt = np.clip(patch - np.float32(0.5 * (lo + hi)), 0.0, None)
        total = float(wgt.sum())
        if total <= 0:
            return None
        ys, xs = np.mgrid[0 : 2 * half + 1, 0 : 2 * half + 1]
        cx = x0 + float((wgt * xs).sum()) / total
        cy = y0 + float((wgt * ys).sum()) / total
    return cx, cy


def cut_template(gray: Gray, xy: tuple[float, float], radius_px: float) -> Gray:
    """The (2t+1, 2t+1) patch around a marker (t = 1.8 r + 2): disc plus part of its dark ring."""
    t = int(np.ceil(1.8 * radius_px)) + 2
    x, y = round(xy[0]), round(xy[1])
    return np.ascontiguousarray(gray[y - t : y + t + 1, x - t : x + t + 1])


@dataclass(frozen=True)
class Candidate:
    """A template match: sub-pixel centre ``xy`` (px) and its NCC ``score``."""

    xy: tuple[float, float]
    score: float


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
        xy = refine_centre(gray, (float(centre[0]), float(centre[1])), radius_px)
        if xy is None or any(np.hypot(xy[0] - c.xy[0], xy[1] - c.xy[1]) < 2 * radius_px for c in out):
            continue
        out.append(Candidate(xy, sc))
    return out, best


def _distance_to_segment(p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))
