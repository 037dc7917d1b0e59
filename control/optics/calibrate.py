"""``python -m metatwin.control.optics.calibrate``: the top camera's intrinsic calibration on the rig.

Hold the screen's checkerboard (7 x 8 squares of ``--square-mm``, default 4.5) still at 10-20
poses spread over the top camera's view and tilted 15-40 deg in different directions; at each
prompt press Enter (``q`` ends). ``--images DIR`` calibrates from saved images instead (``*.png``,
as ``--save-images DIR`` keeps them). Writes ``--out FILE`` (OpenCV FileStorage YAML: ``K``,
``D``, ``image_size``, ``rms``), which a scenario names as ``optics.top_camera.calibration``;
refuses (exit 2, one line) fewer than 5 usable poses or an RMS above 1 px.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from metatwin.control.optics.screen import calibrate_intrinsics, save_intrinsics
from metatwin.core.board import BoardSpec
from metatwin.core.errors import ConfigError, MetatwinError

__all__ = ["main"]


def _from_camera(source: str, width: int | None, height: int | None, save: Path | None) -> list[np.ndarray]:
    from metatwin.rig.cameras import open_mono

    images: list[np.ndarray] = []
    with open_mono(source, width=width, height=height) as cam:
        while True:
            answer = input(f"pose {len(images) + 1}: hold the board still and press Enter (q ends) ")
            if answer.strip().lower() == "q":
                break
            img, _ = cam.capture()
            images.append(img)
            if save is not None:
                save.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(save / f"top_{len(images) - 1:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return images


def _from_folder(folder: Path) -> list[np.ndarray]:
    paths = sorted(folder.glob("*.png"))
    if not paths:
        raise ConfigError(f"{folder}: no *.png images")
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise ConfigError(f"{p}: not a readable image")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m metatwin.control.optics.calibrate",
                                 description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--camera", default="", help="the top camera: device index, video file or URL")
    ap.add_argument("--images", default="", help="calibrate from the *.png images in this folder instead")
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--square-mm", type=float, default=4.5, help="the board's square (mm); 7 x 8 squares")
    ap.add_argument("--save-images", default="", help="keep each pose's image in this folder")
    ap.add_argument("--out", required=True, help="the calibration file to write (YAML)")
    args = ap.parse_args(argv)
    try:
        if bool(args.camera) == bool(args.images):
            raise ConfigError("--camera or --images: give exactly one")
        images = (_from_folder(Path(args.images)) if args.images else
                  _from_camera(args.camera, args.width, args.height, Path(args.save_images) if args.save_images
                               else None))
        cam = calibrate_intrinsics(images, BoardSpec(7, 8, args.square_mm))
        save_intrinsics(args.out, cam)
    except MetatwinError as exc:
        print(f"metatwin: error: {exc}", file=sys.stderr)
        return 2
    k = cam.K
    print(f"top camera: {len(images)} images, RMS {cam.rms_px:.3f} px; fx {k[0, 0]:.1f}, fy {k[1, 1]:.1f}, "
          f"cx {k[0, 2]:.1f}, cy {k[1, 2]:.1f} px, k1 {cam.D[0]:.4f}; written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
