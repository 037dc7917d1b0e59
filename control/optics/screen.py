"""The screen's plane seen by the top camera: from image pixels to millimetres on the screen.

The top camera has its own intrinsic calibration (``K``, ``D``: an OpenCV FileStorage YAML with
``K``, ``D`` and ``image_size``, from :func:`calibrate_intrinsics` on images of the checkerboard,
or the twin camera's exact pinhole). The screen's plane comes from the checkerboard laid flat on
it (:class:`~metatwin.core.board.BoardSpec`, the stereo calibration's board): its corners are found
(:func:`metatwin.control.vision.board.detect_corners`) and ``solvePnP`` gives the board's pose in
the camera. :class:`ScreenMap` then takes a pixel to the point where its ray meets the board's
printed face, in the board's frame (mm): x along its 7-square side, y along its 8-square side,
origin at its centre. The spots lie on that plane (the paper's back), so distances between them
come out in mm whatever the camera's distance and tilt.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.control.vision.board import detect_corners
from metatwin.core.board import BoardSpec
from metatwin.core.errors import ConfigError

__all__ = ["Intrinsics", "ScreenMap", "calibrate_intrinsics", "load_intrinsics", "save_intrinsics",
           "screen_map_from_board"]

#: a board pose whose corners reproject worse than this (px) is refused
MAX_RMS_PX = 1.0


@dataclass(frozen=True)
class Intrinsics:
    """One camera's ``K`` (3, 3) px, distortion ``D`` (5,) (k1, k2, p1, p2, k3), image size (w, h)."""

    K: NDArray[np.float64]
    D: NDArray[np.float64]
    image_size: tuple[int, int]
    rms_px: float = 0.0


def save_intrinsics(path: str | Path, cam: Intrinsics) -> None:
    """Write ``K``, ``D``, ``image_size`` and ``rms`` to an OpenCV FileStorage YAML file."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("K", np.asarray(cam.K, dtype=float))
        fs.write("D", np.asarray(cam.D, dtype=float).reshape(1, 5))
        fs.write("image_size", np.array(cam.image_size, dtype=float).reshape(1, 2))
        fs.write("rms", float(cam.rms_px))
        fs.write("units", "px")
    finally:
        fs.release()


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read a file of :func:`save_intrinsics` (or any FileStorage YAML with ``K``, ``D``,
    ``image_size``); a missing file or key is a one-line :class:`ConfigError`."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such top camera calibration file")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        k, d, size = (fs.getNode(n).mat() for n in ("K", "D", "image_size"))
        rms = fs.getNode("rms").real()
    finally:
        fs.release()
    if k is None or d is None or size is None or k.shape != (3, 3):
        raise ConfigError(f"{p}: expected K (3x3), D and image_size (OpenCV FileStorage YAML)")
    dd = np.zeros(5)
    flat = np.asarray(d, dtype=float).ravel()[:5]
    dd[: flat.size] = flat
    w, h = (round(v) for v in np.asarray(size, dtype=float).ravel()[:2])
    return Intrinsics(np.asarray(k, dtype=float), dd, (w, h), float(rms))


def calibrate_intrinsics(images: Sequence[NDArray[np.uint8]], board: BoardSpec | None = None) -> Intrinsics:
    """One camera's intrinsics from RGB images of the checkerboard at several poses
    (``cv2.calibrateCamera``, k1 free); refuses fewer than 5 usable poses or an RMS above 1 px."""
    b = board or BoardSpec()
    obj, img_pts = [], []
    size: tuple[int, int] | None = None
    for im in images:
        gray = cv2.cvtColor(np.asarray(im), cv2.COLOR_RGB2GRAY)
        size = (gray.shape[1], gray.shape[0])
        corners = detect_corners(gray, b, thorough=True)
        if corners is not None:
            obj.append(b.object_points())
            img_pts.append(corners.astype(np.float32).reshape(-1, 1, 2))
    if size is None or len(obj) < 5:
        raise ConfigError(f"top camera calibration: the board was found in {len(obj)} images; allowed: at least 5")
    flags = cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    rms, k, d, _, _ = cv2.calibrateCamera(obj, img_pts, size, None, None, flags=flags)
    if rms > MAX_RMS_PX:
        raise ConfigError(f"top camera calibration: reprojection RMS {rms:.2f} px; allowed: at most {MAX_RMS_PX} px")
    return Intrinsics(np.asarray(k, dtype=float), np.asarray(d, dtype=float).ravel()[:5], size, float(rms))


@dataclass(frozen=True)
class ScreenMap:
    """Pixel -> screen-plane mm of one camera: the intrinsics and the board's pose in the camera
    (``R`` (3, 3), ``t`` (3,) mm: x_cam = R x_board + t); ``rms_px`` the pose's reprojection RMS."""

    cam: Intrinsics
    R: NDArray[np.float64]
    t: NDArray[np.float64]
    rms_px: float

    def to_mm(self, pixels: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, 2) points on the board plane (mm, board frame) of pixels (n, 2) (NaN stays NaN)."""
        px = np.asarray(pixels, dtype=float).reshape(-1, 2)
        out = np.full(px.shape, np.nan)
        ok = np.all(np.isfinite(px), axis=1)
        if not ok.any():
            return out
        und = cv2.undistortPoints(px[ok].reshape(-1, 1, 2), self.cam.K, self.cam.D).reshape(-1, 2)
        rays = np.column_stack([und, np.ones(len(und))])
        n = self.R[:, 2]
        lam = float(n @ self.t) / (rays @ n)
        pts = rays * lam[:, None]
        board = (pts - self.t) @ self.R  # R^T (P - t)
        out[ok] = board[:, :2]
        return out

    def region(self, half_u_mm: float, half_v_mm: float, margin_px: float = 3.0) -> NDArray[np.bool_]:
        """(H, W) mask of the pixels that see the screen, a rectangle of half sides ``half_u_mm``,
        ``half_v_mm`` centred on the board and aligned with it, less ``margin_px``."""
        w, h = self.cam.image_size
        corners = np.array([[-half_u_mm, -half_v_mm], [half_u_mm, -half_v_mm], [half_u_mm, half_v_mm],
                            [-half_u_mm, half_v_mm]])
        poly = self.to_px(corners)
        mask: Any = np.zeros((h, w), dtype=np.uint8)
        cv2.fillConvexPoly(mask, np.round(poly).astype(np.int32), 1)
        if margin_px > 0:
            k = int(2 * np.ceil(margin_px) + 1)
            mask = cv2.erode(mask, np.ones((k, k), np.uint8))
        return np.asarray(mask, dtype=bool)

    def to_px(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, 2) pixels of points (n, 2) on the board plane (mm, board frame)."""
        p = np.asarray(points_mm, dtype=float).reshape(-1, 2)
        obj = np.column_stack([p, np.zeros(len(p))])
        rvec, _ = cv2.Rodrigues(self.R)
        px, _ = cv2.projectPoints(obj, rvec, self.t, self.cam.K, self.cam.D)
        return np.asarray(px, dtype=float).reshape(-1, 2)


def screen_map_from_board(image: NDArray[np.uint8], cam: Intrinsics, board: BoardSpec | None = None) -> ScreenMap:
    """The :class:`ScreenMap` of an RGB image of the checkerboard laid on the screen; refuses an
    image without the board or a pose that reprojects worse than ``MAX_RMS_PX``."""
    b = board or BoardSpec()
    gray = cv2.cvtColor(np.asarray(image), cv2.COLOR_RGB2GRAY)
    if (gray.shape[1], gray.shape[0]) != tuple(cam.image_size):
        raise ConfigError(f"screen: the image is {gray.shape[1]}x{gray.shape[0]} px, the top camera's calibration "
                          f"{cam.image_size[0]}x{cam.image_size[1]}")
    corners = detect_corners(gray, b)
    if corners is None:
        corners = detect_corners(gray, b, thorough=True)
    if corners is None:
        raise ConfigError("screen: the checkerboard laid on the screen is not found in the top camera's image")
    obj = b.object_points().astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, corners.reshape(-1, 1, 2), cam.K, cam.D, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise ConfigError("screen: the board's pose on the screen could not be solved")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, cam.K, cam.D)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners) ** 2, axis=1))))
    if rms > MAX_RMS_PX:
        raise ConfigError(f"screen: the board's pose reprojects with {rms:.2f} px RMS; allowed: at most {MAX_RMS_PX}")
    rot, _ = cv2.Rodrigues(rvec)
    return ScreenMap(cam, np.asarray(rot, dtype=float), np.asarray(tvec, dtype=float).ravel(), rms)
