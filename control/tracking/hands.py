"""Where the hand comes from: the twin's hand playing its gestures, or the operator's hand in front
of two real cameras. Both are sources of palm frames on a clock; the tracking loop is the same.

- :class:`TwinHand` (twin and HIL): the MuJoCo hand (:class:`metatwin.twin.hand.HandTwin`) plays
  the gesture schedule; frame k is the hand at ``t_k = k / fps`` of its own clock, captured by the
  palm pair, like a recording of the hand processed frame by frame (the paper's semi-real-time
  scheme). Each frame's capture comes with the markers' ground truth.
- :class:`CameraHand` (rig): the palm pair is two more real cameras
  (:func:`metatwin.rig.cameras.parse_sources`: device indices, video files or a replay folder);
  the schedule runs on the wall clock from the first frame, the operator is told which gesture to
  make when it starts, and each frame is captured when the loop is ready for it (no earlier than
  its slot ``k / fps``; slots that passed while the loop worked are skipped).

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
    (the gesture to make, when it starts); ``clock``/``sleep`` the wall clock (s)."""

    live = True

    def __init__(self, source: Any, schedule: Any, prompt: TextIO | None = None,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep) -> None:
        self.source = source
        self.schedule = schedule
        self.prompt = prompt
        self.clock = clock
        self.sleep = sleep

    def reset(self) -> None:
        self._say("hold the hand at rest (palm flat, fingers straight) over the palm cameras")

    def capture(self) -> Frame:
        shot = self.source.capture()
        return Frame(shot.left, shot.right, np.zeros(0), shot.t_left_s, shot.t_right_s)

    def frames(self, fps: float) -> Iterator[HandFrame]:
        """Frames on the wall clock from the first one: slot k at ``k / fps``; a slot the loop
        missed is skipped, so each frame is the hand as it is when the loop asks."""
        start = self.clock()
        k, last = 0, ""
        while k / fps <= self.schedule.duration_s + 1e-9:
            now = self.clock() - start
            if now < k / fps:
                self.sleep(k / fps - now)
            else:
                k = max(k, math.ceil(now * fps - 1e-9))
                if k / fps > self.schedule.duration_s + 1e-9:
                    break
            t = k / fps
            gesture = self.schedule.gesture_at(t)
            if gesture != last:
                self._say(f"t = {t:.1f} s: make the gesture '{gesture}'" if gesture != "rest"
                          else "hold the hand at rest")
                last = gesture
            wall = self.clock()
            yield HandFrame(gesture, t, self.capture(), wall)
            k += 1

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
