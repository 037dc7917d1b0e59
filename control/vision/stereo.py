"""Stereo geometry: triangulation with reprojection residuals, projection, the sample frame.

Points are in left-camera coordinates (mm) unless named otherwise; pixels are (x, y).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.control.vision.calibration import StereoCalibration

F64 = NDArray[np.float64]


def undistort_px(px: F64, k: F64, d: F64) -> F64:
    """(N, 2) observed pixels -> (N, 2) ideal pinhole pixels of the same camera matrix."""
    if not np.any(d):
        return np.asarray(px, float)
    out = cv2.undistortPoints(np.asarray(px, float).reshape(-1, 1, 2), k, d, P=k)
    return np.asarray(out, float).reshape(-1, 2)


def project(cal: StereoCalibration, xyz: F64) -> tuple[F64, F64]:
    """Project (N, 3) left-camera points (mm) into both views: ((N, 2), (N, 2)) px, distortion
    included."""
    pts = np.asarray(xyz, float).reshape(-1, 1, 3)
    zero = np.zeros(3)
    left, _ = cv2.projectPoints(pts, zero, zero, cal.K_left, cal.D_left)
    rvec, _ = cv2.Rodrigues(cal.R)
    right, _ = cv2.projectPoints(pts, rvec, cal.T.reshape(3), cal.K_right, cal.D_right)
    return np.asarray(left, float).reshape(-1, 2), np.asarray(right, float).reshape(-1, 2)


def triangulate(cal: StereoCalibration, left_px: F64, right_px: F64) -> tuple[F64, F64]:
    """Linear (DLT) triangulation of matched (N, 2) pixel pairs.

    Returns (N, 3) points in left-camera coordinates (mm) and the (N,) reprojection residual
    (px): root mean square of the two views' reprojection errors. Pairs that violate the epipolar
    geometry (swapped cameras, wrong calibration, wrong match) have large residuals.
    """
    lp = undistort_px(left_px, cal.K_left, cal.D_left)
    rp = undistort_px(right_px, cal.K_right, cal.D_right)
    p_l, p_r = cal.projection_matrices()
    hom = cv2.triangulatePoints(p_l, p_r, lp.T.astype(float), rp.T.astype(float))
    xyz = (hom[:3] / hom[3]).T
    ql, qr = project(cal, xyz)
    err = np.sqrt(0.5 * (np.sum((ql - left_px) ** 2, axis=1) + np.sum((qr - right_px) ** 2, axis=1)))
    return xyz, err


def fit_sample_frame(
    nominal_xy_mm: F64, xyz: F64, towards_mm: F64 | None = None
) -> tuple[F64, F64, float, F64]:
    """Rigid fit of the nominal flat node grid (K, 2) to measured points (K, 3) (Kabsch).

    Returns the sample frame in left-camera coordinates, rotation (3, 3) (columns: sample x, y,
    normal) and origin (3,) mm, the grid's scale (measured / nominal size, ~1 for a correct
    calibration) and the (K, 3) measured points in the sample frame. A grid of one row or column
    leaves the rotation about its line free: then the normal is taken as the direction from the
    grid towards ``towards_mm`` (3,) (the cameras) made perpendicular to the line.
    """
    p = np.column_stack([nominal_xy_mm, np.zeros(len(nominal_xy_mm))])
    pc, qc = p - p.mean(axis=0), xyz - xyz.mean(axis=0)
    u, sv, vt = np.linalg.svd(qc.T @ pc)
    if sv[1] > 1e-9 * max(sv[0], 1e-300):
        sign = np.sign(np.linalg.det(u @ vt))
        rot = u @ np.diag([1.0, 1.0, sign]) @ vt
    else:
        rot = _line_frame(pc, qc, xyz.mean(axis=0), towards_mm)
    origin = xyz.mean(axis=0) - rot @ p.mean(axis=0)
    scale = float(np.sqrt(np.sum(qc**2) / np.sum(pc**2)))
    return rot, origin, scale, to_sample(rot, origin, xyz)


def _line_frame(pc: F64, qc: F64, centre: F64, towards_mm: F64 | None) -> F64:
    """Rotation for a collinear nominal grid: its line onto the measured line, normal towards the
    cameras (``towards_mm``, default the left camera at the origin)."""
    a = pc[np.argmax(np.linalg.norm(pc, axis=1))]
    a_dir = a / np.linalg.norm(a)
    b_dir = np.linalg.svd(qc)[2][0]
    if b_dir @ (qc.T @ (pc @ a_dir)) < 0:
        b_dir = -b_dir
    view = (np.zeros(3) if towards_mm is None else np.asarray(towards_mm, float)) - centre
    n_meas = view - (view @ b_dir) * b_dir
    n_meas /= np.linalg.norm(n_meas)
    n_nom = np.array([0.0, 0.0, 1.0])
    src = np.column_stack([a_dir, n_nom, np.cross(a_dir, n_nom)])
    dst = np.column_stack([b_dir, n_meas, np.cross(b_dir, n_meas)])
    return np.asarray(dst @ src.T)


def to_sample(rot: F64, origin: F64, xyz: F64) -> F64:
    """(N, 3) left-camera points -> sample-frame coordinates (mm)."""
    return (np.asarray(xyz, float) - origin) @ rot
