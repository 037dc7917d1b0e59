"""Collecting calibration pairs from a live stereo source, one prompted board pose at a time.

Pure apart from the handles passed in: the source (anything whose ``capture()`` returns an object
with ``left``/``right`` RGB uint8 images, e.g. :class:`metatwin.rig.cameras.StereoCamera`), the prompt
(``input``-like: shows a line, returns what the user typed, raises EOFError when input ends) and
the output stream for progress lines.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.control.vision.board import BoardSpec, detect_corners
from metatwin.core.errors import ConfigError

Image = NDArray[np.uint8]


class Shot(Protocol):
    @property
    def left(self) -> Image: ...

    @property
    def right(self) -> Image: ...


class ShotSource(Protocol):
    def capture(self) -> Shot: ...


def average_images(images: Sequence[Image]) -> Image:
    """Pixel-wise mean of still frames (each (H, W, 3) uint8), rounded to uint8."""
    if not images:
        raise ConfigError("average_images: no frames")
    acc = np.zeros(images[0].shape, np.float64)
    for img in images:
        if img.shape != acc.shape:
            raise ConfigError(f"average_images: frame of shape {img.shape}, expected {acc.shape}")
        acc += img
    return np.asarray(np.rint(acc / len(images)), dtype=np.uint8)


def _has_board(img: Image, board: BoardSpec) -> bool:
    """Is the whole board in view (fast search first, the thorough one if that fails)?"""
    gray = np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), np.uint8)
    return detect_corners(gray, board) is not None or detect_corners(gray, board, thorough=True) is not None


def collect_pairs(
    source: ShotSource,
    n_poses: int,
    board: BoardSpec,
    prompt: Callable[[str], str],
    out: TextIO,
    frames_per_pose: int = 8,
) -> list[tuple[Image, Image]]:
    """Prompt for ``n_poses`` board poses; at each, capture ``frames_per_pose`` frames, average
    them and keep the pair if the board is found in both views (else ask again). Typing ``q``
    (or the end of input) stops early; the pairs kept so far are returned."""
    if n_poses < 1 or frames_per_pose < 1:
        raise ConfigError(f"calibrate: need poses >= 1 and frames per pose >= 1, got {n_poses}, {frames_per_pose}")
    pairs: list[tuple[Image, Image]] = []
    while len(pairs) < n_poses:
        try:
            answer = prompt(
                f"pose {len(pairs) + 1}/{n_poses}: put the {board.squares_x}x{board.squares_y} board in a new "
                "place and tilt (whole board in both views), hold it still, press Enter (q to stop): "
            )
        except EOFError:
            out.write(f"input ended after {len(pairs)} poses\n")
            break
        if answer.strip().lower() in ("q", "quit"):
            break
        shots = [source.capture() for _ in range(frames_per_pose)]
        left = average_images([s.left for s in shots])
        right = average_images([s.right for s in shots])
        missing = [name for name, img in (("left", left), ("right", right)) if not _has_board(img, board)]
        if missing:
            out.write(f"  board not found in the {' and '.join(missing)} view; try again\n")
            continue
        pairs.append((left, right))
        out.write(f"  pose {len(pairs)} kept ({board.n_corners} corners in both views)\n")
    return pairs
