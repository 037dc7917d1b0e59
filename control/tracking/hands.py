"""Where the hand comes from: the twin's hand playing its gestures, or the operator's hand in front
of two real cameras. Both are sources of palm frames on a clock; the tracking loop is the same.

- :class:`TwinHand` (twin and HIL): the MuJoCo hand (:class:`metatwin.twin.hand.HandTwin`) plays
  the gesture schedule; frame k is the hand at ``t_k = k / fps`` of its own clock, captured by the
  palm pair, like a recording of the hand processed frame by frame (the paper's semi-real-time
  scheme). Each frame's capture comes with the markers' ground truth.
- :class:`CameraHand` (rig): the palm pair is two more real cameras
  (:func:`metatwin.rig.cameras.parse_sources`: device indices, video files or a replay folder; a
  replay is a recording of the hand, played one pair per frame like the twin's hand);
  the schedule runs on the wall clock from the first frame, the operator is told which gesture to
  make when it starts, and each frame is captured when the loop is ready for it, no earlier than
  its slot ``k / fps`` (slots that passed while the loop worked are skipped), its time the instant
  of its capture.

:func:`render_board_pairs` renders checkerboard poses in the palm pair for its calibration
(``metatwin calibrate --backend twin --scene hand``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Frame
from metatwin.core.errors import ConfigError
from metatwin.twin.gestures import REST

__all__ = ["CameraHand", "HandFrame", "TwinHand", "render_board_pairs"]

Image = NDArray[np.uint8]


@dataclass(frozen=True)
class HandFrame:
    """One capture of the hand: the gesture being made, the instant on the hand's clock (s), the
    capture and the wall instant it was taken (``time.perf_counter``, s)."""

    gesture: str
    t_s: float
    frame: Frame
    wall_s: float


class TwinHand:
    """The twin's hand playing ``schedule`` (:class:`metatwin.twin.gestures.Schedule`), seen by its
    palm pair (``hand``: a :class:`metatwin.twin.hand.HandTwin`)."""

    live = False

    def __init__(self, hand: Any, schedule: Any) -> None:
        self.hand = hand
        self.schedule = schedule

    def reset(self) -> None:
        self.hand.reset()

    def capture(self) -> Frame:
        frame: Frame = self.hand.capture()
        return frame

    def frames(self, fps: float) -> Iterator[HandFrame]:
        """Frame k: the hand posed at ``k / fps`` and captured."""
        for t in self.schedule.frame_times(fps):
            self.hand.play(self.schedule, float(t))
            wall = time.perf_counter()
            yield HandFrame(self.schedule.gesture_at(float(t)), float(t), self.hand.capture(), wall)

    def close(self) -> None:
        self.hand.close()


class CameraHand:
    """The operator's hand seen by a real stereo source (anything with ``capture()`` giving
    ``left``/``right`` RGB images and their times, and ``close()``); ``prompt`` is told what to do
    (the gesture to make, when it starts); ``clock``/``sleep`` the wall clock (s). ``live``: the
    cameras film the hand now (frames on the wall clock); otherwise the source replays a recording
    of it (a folder or video files), one pair per frame at ``k / fps`` of the recording's clock."""

    def __init__(self, source: Any, schedule: Any, prompt: TextIO | None = None,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep,
                 live: bool = True) -> None:
        self.source = source
        self.schedule = schedule
        self.prompt = prompt
        self.clock = clock
        self.sleep = sleep
        self.live = live

    def reset(self) -> None:
        self._say("hold the hand at rest (palm flat, fingers straight) over the palm cameras")

    def capture(self) -> Frame:
        shot = self.source.capture()
        return Frame(shot.left, shot.right, np.zeros(0), shot.t_left_s, shot.t_right_s)

    def frames(self, fps: float) -> Iterator[HandFrame]:
        """Frames on the wall clock from the first one (the rest pose, t = 0), each at the instant
        it is captured: the next slot ``k / fps`` is waited for; when the loop comes back after
        it, the hand is captured at once (the slots it missed are skipped). A replay: one pair
        per frame, frame k at ``k / fps``."""
        if not self.live:
            for t in self.schedule.frame_times(fps):
                wall = self.clock()
                yield HandFrame(self.schedule.gesture_at(float(t)), float(t), self.capture(), wall)
            return
        self._say("hold the hand at rest")
        start = self.clock()  # the first frame is the rest pose at t = 0; the gestures start with it
        yield HandFrame(REST, 0.0, self.capture(), start)
        k, last = 1, REST
        end = self.schedule.duration_s + 1e-9
        while k / fps <= end:
            now = self.clock() - start
            if now < k / fps:
                self.sleep(k / fps - now)
            t = self.clock() - start
            if t > end:
                break
            gesture = self.schedule.gesture_at(t)
            if gesture != last:
                self._say(f"t = {t:.1f} s: make the gesture '{gesture}'" if gesture != REST
                          else "hold the hand at rest")
                last = gesture
            wall = self.clock()
            yield HandFrame(gesture, t, self.capture(), wall)
            k = max(k + 1, math.floor(t * fps + 1e-9) + 1)

    def _say(self, text: str) -> None:
        if self.prompt is not None:
            print(f"[hand] {text}", file=self.prompt, flush=True)

    def close(self) -> None:
        self.source.close()


def render_board_pairs(camera: Any, n_poses: int, seed: int = 0, frames_per_pose: int = 1,
                       pitch_mm: float = 15.0) -> list[tuple[Image, Image]]:
    """``n_poses`` (left, right) RGB pairs of the palm rig's board
    (:data:`metatwin.twin.hand.HAND_BOARD`) posed over the palm, each view the mean of
    ``frames_per_pose`` exposures; poses from :func:`metatwin.control.vision.twin_source.board_poses`
    (inside both views, tilted 15-40 deg, 10-60 mm above the palm: the sample's poses scaled to
    the palm's field)."""
    from metatwin.control.tracking.palm import palm_grid
    from metatwin.control.vision.twin_source import board_poses
    from metatwin.twin.hand import HAND_BOARD, HandSpec, HandTwin

    if n_poses < 1:
        raise ConfigError(f"calibrate: --poses must be >= 1, got {n_poses}")
    rng = np.random.default_rng(seed)
    poses = board_poses(palm_grid(pitch_mm), camera, n_poses, rng, board=HAND_BOARD, height_mm=(10.0, 60.0))
    pairs = []
    with HandTwin(HandSpec(pitch_mm=pitch_mm), camera, seed=1000 * seed, board=True) as hand:
        for pos, quat in poses:
            pairs.append(hand.render_board(pos, quat, frames=frames_per_pose))
    return pairs
