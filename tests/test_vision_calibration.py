"""Stereo calibration on rendered boards, checked against the ideal pinhole of MuJoCo's cameras.

The paper's board (7x8 squares of 2 mm) is posed 20 times over the twin's default 4x4 view at
1280x720 with the default camera noise (8 still exposures averaged per pose). The truth is the
camera model itself: fx = fy = (h/2)/tan(fovy/2), cx = (w-1)/2, cy = (h-1)/2 and the cameras'
poses (DESIGN §3). The calibration is made once for the module.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

from metatwin.control.vision.board import BoardSpec, detect_corners
from metatwin.control.vision.calibration import (
    CalibrationLimits,
    StereoCalibration,
    calibrate_stereo,
    check_calibration,
    load_calibration,
    save_calibration,
)
from metatwin.control.vision.collect import average_images
from metatwin.control.vision.measure import make_reference, measure
from metatwin.control.vision.twin_source import board_poses, ideal_calibration, render_board_pairs
from metatwin.core.errors import MetatwinError
from metatwin.core.samples import get_sample
from metatwin.twin.cameras import CameraSpec, default_camera
from metatwin.twin.models.scene import marker_rig_spec, node_positions, set_node_positions
from metatwin.twin.render import StereoRenderer

SAMPLE = get_sample("4x4")
N_POSES = 20


@pytest.fixture(scope="module")
def camera() -> CameraSpec:
    return default_camera(SAMPLE)


@pytest.fixture(scope="module")
def pairs(camera: CameraSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    return render_board_pairs(SAMPLE, camera, N_POSES, seed=0, frames_per_pose=8)


@pytest.fixture(scope="module")
def calibrated(pairs: list[tuple[np.ndarray, np.ndarray]]) -> StereoCalibration:
    return calibrate_stereo(pairs, BoardSpec())


def test_recovers_the_ideal_pinhole_rotation_and_baseline(
    camera: CameraSpec, calibrated: StereoCalibration, record_property: Callable[[str, object], None]
) -> None:
    ideal = ideal_calibration(camera)
    assert ideal.K_left[0, 0] == pytest.approx((camera.height_px / 2) / math.tan(math.radians(camera.fovy_deg) / 2))
    worst = 0.0
    for k in (calibrated.K_left, calibrated.K_right):
        for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)):
            err = abs(k[i, j] / ideal.K_left[i, j] - 1.0)
            worst = max(worst, err)
            assert err <= 0.005, f"K[{i},{j}] = {k[i, j]:.2f}, ideal {ideal.K_left[i, j]:.2f}"
    d_rot = calibrated.R @ ideal.R.T
    rot_deg = math.degrees(math.acos(np.clip((np.trace(d_rot) - 1.0) / 2.0, -1.0, 1.0)))
    base = calibrated.baseline_mm / ideal.baseline_mm - 1.0
    record_property("intrinsics_max_error", worst)
    record_property("rotation_error_deg", rot_deg)
    record_property("baseline_error", base)
    print(f"calibration: K within {100 * worst:.3f}%, rotation {rot_deg:.4f} deg, baseline {100 * base:+.3f}%, "
          f"RMS {calibrated.rms:.3f} px")
    assert rot_deg <= 0.1
    assert abs(base) <= 0.005
    assert calibrated.n_pairs == N_POSES and calibrated.rms < 0.5


def test_the_file_is_opencv_filestorage_with_the_named_keys(
    calibrated: StereoCalibration, camera: CameraSpec, tmp_path: Path
) -> None:
    path = tmp_path / "cal.yml"
    save_calibration(path, calibrated)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    for key, shape in (("K_left", (3, 3)), ("K_right", (3, 3)), ("R", (3, 3)), ("T", (3, 1)),
                       ("D_left", (1, 5)), ("D_right", (1, 5))):
        assert fs.getNode(key).mat().shape == shape, key
    assert fs.getNode("image_size").mat().ravel().tolist() == [camera.width_px, camera.height_px]
    assert fs.getNode("rms").real() == pytest.approx(calibrated.rms)
    assert fs.getNode("board_squares").mat().ravel().tolist() == [7, 8]
    assert fs.getNode("board_square_mm").real() == 2.0
    assert 0 < fs.getNode("coverage_left").real() <= 1
    fs.release()
    back = load_calibration(path)
    np.testing.assert_allclose(back.K_left, calibrated.K_left)
    np.testing.assert_allclose(back.T, calibrated.T)
    assert back.image_size == calibrated.image_size and back.fingerprint() == calibrated.fingerprint()


def test_a_file_without_a_key_is_refused(calibrated: StereoCalibration, tmp_path: Path) -> None:
    path = tmp_path / "partial.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("K_left", calibrated.K_left)
    fs.release()
    with pytest.raises(MetatwinError, match="has no key 'D_left'"):
        load_calibration(path)


def test_the_world_frame_never_flips(camera: CameraSpec, pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Poses spun by any angle about the board normal: the corners come back in the board's own
    order, so the board pose solved from them is the true one (not mirrored, not turned 180°)."""
    ideal = ideal_calibration(camera)
    poses = board_poses(SAMPLE, camera, N_POSES, np.random.default_rng(0))
    from metatwin.control.vision.twin_source import _world_to_cam

    r_wc, t_wc = _world_to_cam(camera, "left")
    obj = BoardSpec().object_points()
    for (left, _), (pos, quat) in zip(pairs, poses, strict=True):
        corners = detect_corners(np.asarray(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), np.uint8), BoardSpec())
        assert corners is not None
        ok, rvec, tvec = cv2.solvePnP(obj, corners, ideal.K_left, None)
        assert ok
        rot_true = np.zeros(9)
        mujoco.mju_quat2Mat(rot_true, quat)
        r_cb = r_wc @ rot_true.reshape(3, 3)
        d = cv2.Rodrigues(rvec)[0] @ r_cb.T
        angle = math.degrees(math.acos(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0)))
        assert angle < 0.5
        np.testing.assert_allclose(tvec.ravel(), r_wc @ pos + t_wc, atol=0.05)


def test_poor_calibrations_are_refused_with_the_reason(
    calibrated: StereoCalibration, pairs: list[tuple[np.ndarray, np.ndarray]]
) -> None:
    with pytest.raises(MetatwinError, match="reprojection RMS too high"):
        calibrate_stereo(pairs[:6], BoardSpec(), limits=CalibrationLimits(max_rms_px=0.01))
    with pytest.raises(MetatwinError, match="found in both views of only 3 of 3 pairs; need at least 6"):
        calibrate_stereo(pairs[:3], BoardSpec())
    with pytest.raises(MetatwinError, match=r"cover only .* of the image"):
        check_calibration(calibrated, CalibrationLimits(min_coverage=0.9), tilt_deg=40.0)
    with pytest.raises(MetatwinError, match=r"board orientations span only 5\.0°"):
        check_calibration(calibrated, CalibrationLimits(), tilt_deg=5.0)
    blank = np.zeros_like(pairs[0][0])
    with pytest.raises(MetatwinError, match="found in both views of only 0 of 6"):
        calibrate_stereo([(blank, blank)] * 6, BoardSpec())


def test_measuring_with_the_calibrated_cameras_under_default_noise(
    camera: CameraSpec, calibrated: StereoCalibration, record_property: Callable[[str, object], None]
) -> None:
    """End to end: heights of up to ±5 mm, default noise, the calibration made above."""
    spec, nodes = marker_rig_spec(SAMPLE, replace(camera, seed=7))
    model = spec.compile()
    data = mujoco.MjData(model)
    flat = np.column_stack([SAMPLE.node_xy_mm, np.zeros(SAMPLE.n_nodes)])
    set_node_positions(model, data, nodes, flat)
    z0 = node_positions(model, data, nodes)[:, 2]
    rng = np.random.default_rng(8)
    errs = []
    with StereoRenderer(model, replace(camera, seed=7)) as renderer:
        refs = [renderer.render(data) for _ in range(8)]
        ref = make_reference(average_images([r[0] for r in refs]), average_images([r[1] for r in refs]),
                             calibrated, SAMPLE)
        for _ in range(10):
            pos = flat.copy()
            pos[:, 2] = rng.uniform(-5.0, 5.0, SAMPLE.n_nodes)
            set_node_positions(model, data, nodes, pos)
            left, right = renderer.render(data)
            m = measure(left, right, calibrated, ref, SAMPLE)
            truth = node_positions(model, data, nodes)[:, 2] - z0
            errs.append((m.dz_mm - truth)[m.valid])
    err = np.concatenate(errs)
    rms, mean = float(np.sqrt(np.mean(err**2))), float(np.mean(err))
    record_property("calibrated_noisy_dz_rms_mm", rms)
    print(f"calibrated cameras, default noise: dz RMS {rms * 1e3:.1f} um, mean {mean * 1e3:+.2f} um, n {err.size}")
    assert err.size >= 140 and rms <= 0.06 and abs(mean) <= rms / 5
