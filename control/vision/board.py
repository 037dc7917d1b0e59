"""Corner detection on the calibration checkerboard (:class:`~metatwin.core.board.BoardSpec`).

Board frame (mm): x along the 7-square side, y along the 8-square side, z = x × y out of the
printed face, origin at the board centre. Square (i, j) (i = 0..6 along x, j = 0..7 along y) is
black when i + j is even. Inner corner (a, b) (a = 0..5, b = 0..6) lies at
``((a - 2.5) s, (b - 3) s, 0)``; corner arrays are ordered b-major (row b, then a), as OpenCV
returns them for ``pattern_size = (6, 7)``.

A 7x8 board looks the same mirrored along x, so OpenCV may return its corners in mirrored (or
180°-rotated) order. :func:`canonical_corners` fixes the order from two facts that do not depend on
the view: the printed face is seen from its front (handedness) and square (1, 1) is black.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.core.board import BoardSpec


def detect_corners(
    gray: NDArray[np.uint8], board: BoardSpec, thorough: bool = False
) -> NDArray[np.float64] | None:
    """Find the board's inner corners in a grayscale image (H, W) with ``findChessboardCornersSB``
    (``thorough``: exhaustive search and accuracy mode, ~4x slower, for real photographs).

    Returns (C, 2) pixel positions in canonical order, or None if the board is not found.
    """
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY if thorough else 0
    found, corners = cv2.findChessboardCornersSB(gray, board.pattern_size, flags=flags)
    if not found or corners is None:
        return None
    return canonical_corners(gray, np.asarray(corners, dtype=np.float64).reshape(-1, 2), board)


def canonical_corners(
    gray: NDArray[np.uint8], corners: NDArray[np.float64], board: BoardSpec
) -> NDArray[np.float64] | None:
    """Reorder (C, 2) detected corners into the board's canonical order.

    Of the four orders a detector can return (identity, mirrored in a, mirrored in b, rotated
    180°), keep the one where the board is seen from its front (in image coordinates, y down,
    the cross product of the a- and b-directions is negative) and the square between corners
    (0, 0) and (1, 1) is black. Returns None when no order satisfies both (not this board).
    """
    nx, ny = board.pattern_size
    grid = corners.reshape(ny, nx, 2)
    candidates = [grid, grid[:, ::-1], grid[::-1, :], grid[::-1, ::-1]]
    for g in candidates:
        da = g[0, -1] - g[0, 0]
        db = g[-1, 0] - g[0, 0]
        if da[0] * db[1] - da[1] * db[0] >= 0:
            continue
        if _square_is_dark(gray, g) == board.is_black(1, 1):
            return g.reshape(-1, 2).copy()
    return None


def _square_is_dark(gray: NDArray[np.uint8], g: NDArray[np.float64]) -> bool:
    """Is the square centred between corners (0,0), (0,1), (1,0), (1,1) darker than its
    neighbour between (0,1) and (1,2)?"""
    first = g[0:2, 0:2].reshape(-1, 2).mean(axis=0)
    second = g[0:2, 1:3].reshape(-1, 2).mean(axis=0)
    return _sample(gray, first) < _sample(gray, second)


def _sample(gray: NDArray[np.uint8], xy: NDArray[np.float64]) -> float:
    h, w = gray.shape[:2]
    x = int(np.clip(round(float(xy[0])), 1, w - 2))
    y = int(np.clip(round(float(xy[1])), 1, h - 2))
    return float(gray[y - 1 : y + 2, x - 1 : x + 2].mean())
