"""A sequence's side-by-side clip (``metatwin run SEQ.toml --video FILE.mp4``).

Each capture becomes one video frame of three panels: the rendered twin (the middle of the left
camera's image, at the panel's 4:3), the target surface at the capture's instant and the error
map of the measured surface against it, both interpolated over the sample
(:func:`metatwin.control.report.interpolate`) and coloured on fixed scales (the target by the
sequence's peak displacement, the error on +-5% of L), with the time and the max |e| written on
them. OpenCV's VideoWriter writes it (``mp4v``) at the sequence's frame rate.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.control.report import interpolate
from metatwin.core.errors import DeviceError
from metatwin.core.samples import Sample

__all__ = ["ERROR_SPAN", "SequenceVideo"]

#: the error map's colour span: +-5% of L
ERROR_SPAN = 0.05
PANEL = (320, 240)  # (width, height) px of each panel


def _heat(values: NDArray[np.float64], span: float) -> NDArray[np.uint8]:
    """(n, n) values in [-span, span] as a BGR panel (blue low, red high), PANEL sized."""
    unit = np.clip(0.5 + 0.5 * np.asarray(values) / max(span, 1e-12), 0.0, 1.0)
    img = cv2.applyColorMap((255 * unit).astype(np.uint8), cv2.COLORMAP_JET)
    return cv2.resize(img[::-1], PANEL, interpolation=cv2.INTER_NEAREST)  # y up


class SequenceVideo:
    """Writes the clip to ``path`` at ``fps``; ``scale_mm``: the target panel's colour span."""

    def __init__(self, path: str | Path, sample: Sample, fps: float, scale_mm: float) -> None:
        self.path = Path(path)
        self.sample = sample
        self.scale_mm = float(scale_mm)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        size = (3 * PANEL[0], PANEL[1])
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
        if not self._writer.isOpened():
            raise DeviceError(f"--video: cannot write {self.path} (OpenCV's VideoWriter, mp4v)")
        self.frames = 0

    def add(self, image_rgb: NDArray[np.uint8], target_mm: NDArray[np.float64], measured_mm: NDArray[np.float64],
            valid: NDArray[np.bool_], t_s: float, max_abs_error: float) -> None:
        """One capture: the rendered image (H, W, 3) RGB, the target and the measured node
        displacements (K,) (mm; invalid nodes take the target's value), the instant and the max |e|."""
        img = np.asarray(image_rgb)
        h, w = img.shape[:2]
        keep = min(w, h * PANEL[0] // PANEL[1])  # the middle of the view at the panel's aspect
        img = img[:, (w - keep) // 2:(w + keep) // 2]
        cam = cv2.resize(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), PANEL, interpolation=cv2.INTER_AREA)
        _, _, zt = interpolate(self.sample, np.asarray(target_mm, dtype=float))
        _, _, zm = interpolate(self.sample, np.where(valid, measured_mm, target_mm))
        target = _heat(zt, self.scale_mm)
        error = _heat((zm - zt) / self.sample.length_mm, ERROR_SPAN)
        for img, text in ((cam, f"twin  t = {t_s:.3f} s"), (target, "target"),
                          (error, f"error  max |e| {100 * max_abs_error:.2f}% L")):
            cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        self._writer.write(np.hstack([cam, target, error]))
        self.frames += 1

    def close(self) -> None:
        self._writer.release()
