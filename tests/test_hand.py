"""The hand to track (twin/hand.py, twin/gestures.py): its palm follows its joints (against an
independent planar chain), its gestures move smoothly, and on rendered frames the palm pair
calibrates (metatwin calibrate --scene hand) and measures the palm markers, flagging hidden ones."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from metatwin.control.cli import main
from metatwin.control.tracking.hands import TwinHand
from metatwin.control.tracking.palm import PalmMapping, palm_grid, palm_measure
from metatwin.control.vision.calibration import load_calibration
from metatwin.core.errors import ConfigError
from metatwin.twin.gestures import FINGERS, GESTURES, HAND_JOINTS, gesture_pose, pose_vector, schedule
from metatwin.twin.hand import HandSpec, HandTwin, default_hand_camera, palm_angles


def chain_markers(spec: HandSpec, c: int, arch: float, cmc: float, bends: tuple[float, float, float]) -> np.ndarray:
    """(4, 3) markers of palm column ``c`` from its joint angles (deg), by hand: a planar chain in
    (y, z) hinged on the palm's top face (cmc at the wrist, bends between segments), then the
    strip rotated about the y axis through x = 0 by the arch."""
    ys = spec.segment_bounds_y_mm()
    rows = (np.arange(4) - 1.5) * spec.pitch_mm
    x = (c - 1.5) * spec.pitch_mm
    hinge = np.array([ys[0], 0.0])
    theta = math.radians(cmc)
    out = []
    for k in range(4):
        if k:
            hinge = hinge + (ys[k] - ys[k - 1]) * np.array([math.cos(theta), math.sin(theta)])
            theta += math.radians(bends[k - 1])
        y, z = hinge + (rows[k] - ys[k]) * np.array([math.cos(theta), math.sin(theta)])
        psi = math.radians(arch)
        out.append([x * math.cos(psi) + z * math.sin(psi), y, -x * math.sin(psi) + z * math.cos(psi)])
    return np.array(out)


def test_the_palm_markers_ride_on_the_joints_of_the_hand():
    spec = HandSpec()
    with HandTwin(spec) as hand:
        rest = hand.marker_xyz_mm()
        assert np.allclose(rest[:, :2], spec.marker_xy_mm) and np.allclose(rest[:, 2], rest[0, 2], atol=1e-9)
        pose = pose_vector({"little_mcp": 40, "ring_mcp": 25, "middle_mcp": -10, "index_mcp": 30, "index_abd": 8,
                            "thumb_cmc_opp": 20, "thumb_cmc_flex": 30})
        hand.set_pose(pose)
        got = hand.marker_xyz_mm()
        palm = palm_angles(pose, spec).reshape(4, 5)
        for c in range(4):
            arch, cmc, b1, b2, b3 = palm[c]
            want = chain_markers(spec, c, arch, cmc, (b1, b2, b3))
            lift = np.array([0.0, 0.0, rest[0, 2]])  # the marker pad's thickness above the skin
            assert np.allclose(got[c::4], want + lift, atol=2e-3), c
        assert np.allclose(hand.marker_dz_mm(), got[:, 2] - rest[:, 2])
    # the coupling, by hand: the little finger alone moves its column and, by half as much, the ring's
    m = 40.0
    angles = palm_angles(pose_vector({"little_mcp": m}), spec).reshape(4, 5)
    w = spec.neighbour_weight
    assert angles[0, 1] == pytest.approx(spec.cmc_gain[0] * m / (1 + w))
    assert angles[1, 2] == pytest.approx(spec.bend_gain * w * m / (1 + 2 * w))
    assert np.allclose(angles[2:, 1:], 0.0)
    assert angles[0, 0] == pytest.approx(spec.arch_gain * m / 4) and angles[3, 0] == pytest.approx(-angles[0, 0])


def test_gestures_play_smoothly_from_rest_and_back():
    sched = schedule(["index", "grip"], rise_s=1.0, hold_s=0.5, release_s=1.0)
    assert sched.duration_s == pytest.approx(5.0)
    assert np.allclose(sched.pose_at(0.0), 0.0) and np.allclose(sched.pose_at(5.0), 0.0)
    assert np.allclose(sched.pose_at(1.2), gesture_pose("index"))
    assert [sched.gesture_at(t) for t in (0.0, 0.5, 2.5, 2.6, 5.0)] == ["rest", "index", "index", "grip", "grip"]
    t = np.linspace(0.0, 5.0, 2001)
    q = np.array([sched.pose_at(x) for x in t])
    dq = np.diff(q, axis=0) / np.diff(t)[:, None]
    peak = max(np.abs(gesture_pose(g)).max() for g in ("index", "grip"))
    assert np.abs(dq).max() < 1.9 * peak / 1.0 + 1e-6  # minimum jerk peaks at 1.875 x the mean rate
    assert np.abs(dq[0]).max() < 1e-2 and np.abs(np.diff(dq, axis=0)).max() < 1.0  # starts at rest, no jumps
    assert len(GESTURES) == 8 and {j.split("_")[0] for j in HAND_JOINTS} == {*FINGERS, "thumb"}
    with pytest.raises(ConfigError, match="unknown gesture 'wave'"):
        schedule(["wave"])


@pytest.fixture(scope="module")
def palm_calibration(tmp_path_factory):
    out = tmp_path_factory.mktemp("palm") / "palm.yml"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["calibrate", "--backend", "twin", "--scene", "hand", "--out", str(out), "--poses", "10",
                   "--frames-per-pose", "4", "--set", "camera.width_px=640", "--set", "camera.height_px=360",
                   "--json"])
    assert rc == 0
    return out, json.loads(buf.getvalue())


def test_the_palm_pair_calibrates_like_the_samples(palm_calibration):
    path, result = palm_calibration
    cal = load_calibration(path)  # the same FileStorage format as the sample pair's
    assert cal.image_size == (640, 360) and cal.board.square_mm == 8.0
    errs = result["ideal_errors"]  # at half the resolution and half the poses of a real calibration
    assert errs["max_intrinsics_error_pct"] < 1.5 and abs(errs["baseline_error_pct"]) < 1.0
    assert errs["rotation_error_deg"] < 0.2 and result["rms"] < 0.5


def test_rendered_palm_markers_are_measured_and_hidden_ones_flagged(palm_calibration):
    camera = replace(default_hand_camera(), width_px=640, height_px=360)
    cal = load_calibration(palm_calibration[0])
    grid = palm_grid()
    with HandTwin(camera=camera) as hand:
        palm = palm_measure(TwinHand(hand, schedule(["little"])), cal, grid, reference_frames=2)
        for gesture in ("little", "grip"):
            hand.set_gesture(gesture)
            frame = hand.capture()
            r = palm(frame)
            assert r.valid.all(), r.reasons
            err = r.dz_mm - frame.truth_dz_mm
            assert np.abs(frame.truth_dz_mm).max() > 4.0  # millimetres of palm motion ...
            assert np.sqrt(np.mean(err**2)) < 0.3 and np.abs(err).max() < 0.8  # ... measured to tenths
        # the thumb swung across the palm hides the index column from one camera: flagged, not used
        hand.set_pose(pose_vector({"thumb_cmc_opp": 45, "thumb_cmc_flex": 25, "thumb_mcp": 30, "thumb_ip": 30}))
        r = palm(hand.capture())
        lost = r.lost
        assert len(lost) >= 2 and all(i % 4 >= 2 for i in lost)  # on the +x side, behind the thumb
        assert all(r.reasons[i] for i in lost) and np.isnan(r.dz_mm[list(lost)]).all()
        _, has_target, _ = PalmMapping(0.24, 2.7).targets(r)
        assert not has_target[list(lost)].any() and has_target.sum() == 16 - len(lost)
