"""The rig's side of hand tracking: the operator's hand in front of two more cameras (the frames'
wall clock, with slots the loop missed skipped), and a recording of a hand replayed through them
(here rendered palm frames), tracked by the same loop."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_control_fake import FakePlant

from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario
from metatwin.control.tracking.hands import CameraHand
from metatwin.control.vision.calibration import save_calibration
from metatwin.control.vision.twin_source import ideal_calibration
from metatwin.rig.cameras import StereoShot
from metatwin.twin.gestures import schedule
from metatwin.twin.hand import HandTwin, default_hand_camera

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "4x4_hand_tracking.toml"


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class Shots:
    def __init__(self, clock: Clock) -> None:
        self.clock, self.n, self.closed = clock, 0, False

    def capture(self) -> StereoShot:
        self.n += 1
        img = np.zeros((4, 4, 3), np.uint8)
        return StereoShot(img, img, self.clock(), self.clock())

    def close(self) -> None:
        self.closed = True


def test_live_frames_wait_for_their_slot_and_skip_the_missed_ones():
    clock = Clock()
    shots = Shots(clock)
    said = []

    class Prompt:
        def write(self, text: str) -> None:
            said.append(text)

        def flush(self) -> None:
            pass

    hand = CameraHand(shots, schedule(["index"], 1.0, 0.0, 1.0), prompt=Prompt(), clock=clock, sleep=clock.sleep)
    got = []
    for hf in hand.frames(2.0):  # slots every 0.5 s over the 2 s schedule
        got.append((hf.t_s, hf.gesture))
        clock.t += 0.2 if hf.t_s != 0.5 else 1.2  # the loop works; once it overruns by two slots
    assert got == [(0.0, "rest"), (0.5, "index"), (pytest.approx(1.7), "index"), (2.0, "index")]
    assert shots.n == 4 and any("make the gesture 'index'" in s for s in said)
    hand.close()
    assert shots.closed


def test_a_rig_run_tracks_the_hand_seen_by_replayed_palm_cameras(tmp_path):
    camera = replace(default_hand_camera(), width_px=640, height_px=360)
    sched = schedule(["little"], 0.5, 0.0, 0.5)
    replay = tmp_path / "palm"
    replay.mkdir()
    with HandTwin(camera=camera) as hand:  # what the real palm cameras would see: the rest, then the frames
        shots = [hand.capture()]
        for t in sched.frame_times(2.0):
            hand.play(sched, float(t))
            shots.append(hand.capture())
    for k, f in enumerate(shots):
        for side, img in (("left", f.left), ("right", f.right)):
            cv2.imwrite(str(replay / f"{side}_{k:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    save_calibration(tmp_path / "palm.yml", ideal_calibration(camera))
    scn = load_scenario(SCENARIO, {"measurement.source": "truth", "tracking.gestures": "little",
                                   "tracking.rise_s": "0.5", "tracking.hold_s": "0", "tracking.release_s": "0.5",
                                   "tracking.fps": "2", "tracking.reference_frames": "1",
                                   "tracking.cameras": str(replay), "tracking.calibration": str(tmp_path / "palm.yml")})
    run = run_scenario(scn, backend="rig", out_dir=tmp_path / "run", progress=None, plant=FakePlant(gain=1.2),
                       reference=FakePlant())
    frames = run.summary["frames"]
    assert [(f["gesture"], f["t_s"]) for f in frames] == [("rest", 0.0), ("little", 0.5), ("little", 1.0)]
    assert run.summary["tracking"]["response_ms"] == 0.0  # on the rig the settle pause is in the wall time
    # the replayed palm, measured by the palm pair, is the sample's target: the little finger's peak
    with HandTwin(camera=camera) as hand:
        hand.play(sched, 0.5)
        peak = 0.24 * float(np.abs(hand.marker_dz_mm()).max())
    assert frames[1]["target_peak_mm"] == pytest.approx(peak, abs=0.1) and peak > 1.0
    assert frames[2]["target_peak_mm"] < 0.15 * peak  # back at rest, within the palm pair's noise at 640 px
    assert all(f["lost_markers"] == [] and f["iterations"] <= 3 for f in frames[1:])
