"""Stereo calibration from checkerboard pairs, and its one file format (OpenCV FileStorage YAML).

Conventions (OpenCV): ``K_*`` (3, 3) camera matrices (px), ``D_*`` (1, 5) distortion
(k1, k2, p1, p2, k3), ``R`` (3, 3) and ``T`` (3, 1) (mm) take left-camera coordinates to
right-camera coordinates (x_r = R x_l + T), ``image_size`` = (width, height) px, ``rms`` the
stereo reprojection RMS (px). Distortion is fixed to zero by default: with a narrow field of view
free k2/k3 are not observable and blow up (DESIGN §4).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.control.vision.board import BoardSpec, detect_corners
from metatwin.core.errors import ConfigError, MetatwinError

Image = NDArray[np.uint8]
DISTORTION_MODELS = ("none", "k1", "k1k2", "full")
_KEYS = ("K_left", "D_left", "K_right", "D_right", "R", "T", "image_size", "rms")


@dataclass(frozen=True)
class CalibrationLimits:
    """What a calibration must reach to be accepted."""

    max_rms_px: float = 1.0
    min_pairs: int = 6
    min_coverage: float = 0.15  # fraction of each image covered by the boards' corner hulls
    min_tilt_range_deg: float = 10.0  # spread of board orientations (focal length observability)


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A calibrated stereo pair (see the module docstring for conventions and units)."""

    K_left: NDArray[np.float64]
    D_left: NDArray[np.float64]
    K_right: NDArray[np.float64]
    D_right: NDArray[np.float64]
    R: NDArray[np.float64]
    T: NDArray[np.float64]
    image_size: tuple[int, int]
    board: BoardSpec = field(default_factory=BoardSpec)
    rms: float = 0.0
    rms_left: float = 0.0
    rms_right: float = 0.0
    n_pairs: int = 0
    coverage_left: float = 0.0
    coverage_right: float = 0.0

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    def fingerprint(self) -> str:
        """A short digest of the camera matrices, distortion, R, T and image size (which
        calibration a reference was made with)."""

        h = hashlib.sha1()
        for a in (self.K_left, self.D_left, self.K_right, self.D_right, self.R, self.T):
            h.update(np.round(np.asarray(a, float), 9).tobytes())
        h.update(repr(tuple(self.image_size)).encode())
        return h.hexdigest()[:16]

    def camera_centres_mm(self) -> NDArray[np.float64]:
        """(2, 3) centres of the left and right cameras in left-camera coordinates (mm)."""
        return np.vstack([np.zeros(3), (-self.R.T @ self.T.reshape(3)).reshape(3)])

    def projection_matrices(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(3, 4) projection matrices of the left and right cameras in left-camera coordinates."""
        p_l = self.K_left @ np.hstack([np.eye(3), np.zeros((3, 1))])
        p_r = self.K_right @ np.hstack([self.R, self.T.reshape(3, 1)])
        return p_l, p_r


def calibrate_stereo(
    pairs: Sequence[tuple[Image, Image]],
    board: BoardSpec,
    distortion: str = "none",
    limits: CalibrationLimits | None = None,
    thorough: bool = False,
) -> StereoCalibration:
    """Calibrate both cameras and their relative pose from (left, right) RGB image pairs
    (each (H, W, 3) uint8); ``distortion`` selects the free coefficients (``none``: all fixed at
    zero), ``thorough`` the slower corner search for real photographs. Raises
    :class:`MetatwinError` naming the reason when the board is found in too few pairs, or the RMS,
    coverage or pose spread is poor."""
    lim = limits or CalibrationLimits()
    if distortion not in DISTORTION_MODELS:
        raise ConfigError(f"calibrate: distortion must be one of {', '.join(DISTORTION_MODELS)}, got {distortion!r}")
    if not pairs:
        raise MetatwinError("calibrate: no image pairs given")
    size = (int(pairs[0][0].shape[1]), int(pairs[0][0].shape[0]))
    obj = board.object_points()
    pts_l: list[NDArray[np.float32]] = []
    pts_r: list[NDArray[np.float32]] = []
    for k, (left, right) in enumerate(pairs):
        for name, img in (("left", left), ("right", right)):
            if (img.shape[1], img.shape[0]) != size:
                raise ConfigError(f"calibrate: pair {k} {name} is {img.shape[1]}x{img.shape[0]}, "
                                  f"expected {size[0]}x{size[1]}")
        c_l = detect_corners(_gray(left), board, thorough)
        c_r = detect_corners(_gray(right), board, thorough)
        if c_l is not None and c_r is not None:
            pts_l.append(c_l.astype(np.float32).reshape(-1, 1, 2))
            pts_r.append(c_r.astype(np.float32).reshape(-1, 1, 2))
    n = len(pts_l)
    if n < lim.min_pairs:
        raise MetatwinError(
            f"calibrate: the {board.squares_x}x{board.squares_y} board was found in both views of only "
            f"{n} of {len(pairs)} pairs; need at least {lim.min_pairs}"
        )
    objs = [obj.reshape(-1, 1, 3)] * n
    flags = _mono_flags(distortion)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms_l, k_l, d_l, rv_l, _ = cv2.calibrateCamera(objs, pts_l, size, None, None, flags=flags, criteria=crit)
    rms_r, k_r, d_r, _rv_r, _ = cv2.calibrateCamera(objs, pts_r, size, None, None, flags=flags, criteria=crit)
    rms, k_l, d_l, k_r, d_r, rot, t, _, _ = cv2.stereoCalibrate(
        objs, pts_l, pts_r, k_l, d_l, k_r, d_r, size, flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit
    )
    cal = StereoCalibration(
        K_left=np.asarray(k_l, float), D_left=_dist5(np.asarray(d_l, float)), K_right=np.asarray(k_r, float),
        D_right=_dist5(np.asarray(d_r, float)), R=np.asarray(rot, float), T=np.asarray(t, float).reshape(3, 1),
        image_size=size, board=board, rms=float(rms), rms_left=float(rms_l), rms_right=float(rms_r),
        n_pairs=n, coverage_left=coverage(pts_l, size), coverage_right=coverage(pts_r, size),
    )
    check_calibration(cal, lim, tilt_range_deg([np.asarray(r, float) for r in rv_l]))
    return cal


def check_calibration(cal: StereoCalibration, lim: CalibrationLimits, tilt_deg: float) -> None:
    """Raise :class:`MetatwinError` with the reason if ``cal`` is not good enough."""
    if not (cal.rms <= lim.max_rms_px and max(cal.rms_left, cal.rms_right) <= lim.max_rms_px):
        raise MetatwinError(
            f"calibrate: reprojection RMS too high (stereo {cal.rms:.3f} px, left {cal.rms_left:.3f}, "
            f"right {cal.rms_right:.3f}; limit {lim.max_rms_px} px): blurred or moving board?"
        )
    cov = min(cal.coverage_left, cal.coverage_right)
    if cov < lim.min_coverage:
        raise MetatwinError(
            f"calibrate: the boards cover only {cov:.0%} of the image (limit {lim.min_coverage:.0%}); "
            "move the board over more of the field of view"
        )
    if tilt_deg < lim.min_tilt_range_deg:
        raise MetatwinError(
            f"calibrate: board orientations span only {tilt_deg:.1f}° (limit {lim.min_tilt_range_deg}°); "
            "tilt the board more between poses"
        )


def coverage(points: Sequence[NDArray[np.float32]], size: tuple[int, int], cell_px: int = 8) -> float:
    """Fraction of the image (w, h) covered by the union of the corner sets' convex hulls."""
    w, h = size
    mask = np.zeros((h // cell_px + 1, w // cell_px + 1), np.uint8)
    for p in points:
        hull = cv2.convexHull((p.reshape(-1, 2) / cell_px).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


def tilt_range_deg(rvecs: Sequence[NDArray[np.float64]]) -> float:
    """Largest angle (deg) between any two board normals seen by one camera."""
    normals = np.array([cv2.Rodrigues(np.asarray(r, float))[0][:, 2] for r in rvecs])
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    return float(math.degrees(np.arccos(cosines.min())))


def save_calibration(path: str | Path, cal: StereoCalibration) -> None:
    """Write ``cal`` as OpenCV FileStorage YAML (keys: K_left, D_left, K_right, D_right, R, T,
    image_size [w, h], rms, plus rms_left/right, n_pairs, coverage_left/right, board_*)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise ConfigError(f"calibration: cannot write {path}")
    try:
        fs.write("K_left", cal.K_left)
        fs.write("D_left", cal.D_left)
        fs.write("K_right", cal.K_right)
        fs.write("D_right", cal.D_right)
        fs.write("R", cal.R)
        fs.write("T", cal.T)
        fs.write("image_size", np.array([cal.image_size], dtype=np.int32))
        fs.write("rms", float(cal.rms))
        fs.write("rms_left", float(cal.rms_left))
        fs.write("rms_right", float(cal.rms_right))
        fs.write("n_pairs", int(cal.n_pairs))
        fs.write("coverage_left", float(cal.coverage_left))
        fs.write("coverage_right", float(cal.coverage_right))
        fs.write("board_squares", np.array([[cal.board.squares_x, cal.board.squares_y]], dtype=np.int32))
        fs.write("board_square_mm", float(cal.board.square_mm))
        fs.write("units", "mm")
    finally:
        fs.release()



def load_calibration(path: str | Path) -> StereoCalibration:
    """Read a file written by :func:`save_calibration` (or any FileStorage file with its keys)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration: no file {p}")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ConfigError(f"calibration: {p} is not an OpenCV FileStorage file")
    try:
        for key in _KEYS:
            if fs.getNode(key).empty():
                raise ConfigError(f"calibration: {p} has no key '{key}' (expected {', '.join(_KEYS)})")
        mats = {k: _mat(fs, k, p) for k in ("K_left", "D_left", "K_right", "D_right", "R", "T", "image_size")}
        for k, shape in (("K_left", (3, 3)), ("K_right", (3, 3)), ("R", (3, 3))):
            if mats[k].shape != shape:
                raise ConfigError(f"calibration: {p} key '{k}' has shape {mats[k].shape}, expected {shape}")
        if mats["T"].size != 3 or mats["image_size"].size != 2:
            raise ConfigError(f"calibration: {p} keys 'T' and 'image_size' need 3 and 2 values")
        size = mats["image_size"].ravel()
        squares = fs.getNode("board_squares")
        sq = squares.mat().ravel() if not squares.empty() else np.array([7, 8])
        side = fs.getNode("board_square_mm")
        board = BoardSpec(int(sq[0]), int(sq[1]), side.real() if not side.empty() else 2.0)

        def real(key: str) -> float:
            node = fs.getNode(key)
            return float(node.real()) if not node.empty() else 0.0

        return StereoCalibration(
            K_left=mats["K_left"], D_left=_dist5(mats["D_left"]), K_right=mats["K_right"],
            D_right=_dist5(mats["D_right"]), R=mats["R"], T=mats["T"].reshape(3, 1),
            image_size=(int(size[0]), int(size[1])), board=board, rms=real("rms"),
            rms_left=real("rms_left"), rms_right=real("rms_right"), n_pairs=int(real("n_pairs")),
            coverage_left=real("coverage_left"), coverage_right=real("coverage_right"),
        )
    finally:
        fs.release()


def _mat(fs: cv2.FileStorage, key: str, path: Path) -> NDArray[np.float64]:
    m = fs.getNode(key).mat()
    if m is None:
        raise ConfigError(f"calibration: {path} key '{key}' is not a matrix")
    return np.asarray(m, dtype=float)


def _mono_flags(distortion: str) -> int:
    fixed = {
        "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3,
        "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3,
        "k1k2": cv2.CALIB_FIX_K3,
        "full": 0,
    }[distortion]
    tangential = cv2.CALIB_ZERO_TANGENT_DIST if distortion != "full" else 0
    return fixed | tangential


def _dist5(d: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.zeros((1, 5))
    flat = np.asarray(d, float).ravel()[:5]
    out[0, : flat.size] = flat
    return out


def _gray(img: Image) -> Image:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), np.uint8) if img.ndim == 3 else img
