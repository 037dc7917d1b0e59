"""Image files of the stereo pipeline: stereo pairs on disk, the reference folder, the truth file.

The one module of :mod:`metatwin.control.vision` that reads image files. Images are returned as (H, W, 3)
uint8 RGB (OpenCV's BGR converted here). A frame folder, as written by
``metatwin settle --save-frames DIR``, holds ``left.png``, ``right.png`` and, for rendered frames,
``truth.json`` (sample name, node names, ``node_dz_mm``). A folder of calibration pairs holds
``left_<tag>.<ext>`` / ``right_<tag>.<ext>`` files with the same tags.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

Image = NDArray[np.uint8]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def read_image(path: str | Path, role: str = "image") -> Image:
    """Read one image file as RGB uint8; ConfigError naming the file and what is wrong."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{role} {p}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError(f"{role} {p}: not a readable image (expected one of {', '.join(IMAGE_SUFFIXES)})")
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def read_pair(left: str | Path, right: str | Path, role: str = "frame") -> tuple[Image, Image]:
    """Read a (left, right) pair; both must have the same size."""
    a = read_image(left, f"{role} left image")
    b = read_image(right, f"{role} right image")
    if a.shape != b.shape:
        raise ConfigError(f"{role}: {left} is {a.shape[1]}x{a.shape[0]} but {right} is {b.shape[1]}x{b.shape[0]}")
    return a, b


def frame_folder(folder: str | Path, role: str = "reference") -> tuple[Path, Path]:
    """The ``left.png``/``right.png`` of a frame folder; ConfigError if the folder or a file is missing."""
    d = Path(folder)
    if not d.is_dir():
        raise ConfigError(f"{role} {d}: no such folder (expected a folder with left.png and right.png)")
    paths = (d / "left.png", d / "right.png")
    for p in paths:
        if not p.is_file():
            raise ConfigError(f"{role} {d}: missing {p.name} (expected left.png and right.png, "
                              "as written by metatwin settle --save-frames)")
    return paths


def pair_folder(folder: str | Path) -> list[tuple[Path, Path]]:
    """Calibration pairs of a folder: every ``left_<tag>.<ext>`` with its ``right_<tag>.<ext>``,
    sorted by tag (a folder with just ``left.png``/``right.png`` is one pair)."""
    d = Path(folder)
    if not d.is_dir():
        raise ConfigError(f"--images {d}: no such folder")
    lefts = sorted(p for p in d.iterdir() if p.name.startswith("left_") and p.suffix.lower() in IMAGE_SUFFIXES)
    pairs = []
    for left in lefts:
        right = left.with_name("right_" + left.name[len("left_"):])
        if not right.is_file():
            raise ConfigError(f"--images {d}: {left.name} has no partner {right.name}")
        pairs.append((left, right))
    if not pairs and (d / "left.png").is_file() and (d / "right.png").is_file():
        pairs.append((d / "left.png", d / "right.png"))
    if not pairs:
        raise ConfigError(f"--images {d}: no image pairs (expected left_<tag>.png and right_<tag>.png files)")
    return pairs


def read_truth(folder: str | Path) -> dict[str, Any] | None:
    """The ``truth.json`` of a frame folder, or None if there is none; ConfigError if unreadable."""
    p = Path(folder) / "truth.json"
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{p}: not a readable JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a JSON object with keys such as 'sample' and 'node_dz_mm'")
    return data
