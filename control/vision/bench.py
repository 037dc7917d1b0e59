"""``metatwin bench vision``: median time of one measure cycle on the twin (a benchmark).

One cycle = capture (the twin poses its rods and renders both cameras with the default sensor
model) + detection (template search near the predicted positions, sub-pixel centroids) +
triangulation, against a flat reference, for the 4x4 sample at 640x480, 1280x720 and 1920x1080.
The settle (physics) before each capture is not timed. Prints the medians (s), their split into
capture and detection, and the measured height error against the twin's ground truth (mm RMS).
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from metatwin.control.vision.measure import make_reference, measure
from metatwin.core.figures import emit_figures
from metatwin.core.samples import get_sample
from metatwin.twin.cameras import default_camera

RESOLUTIONS = ((640, 480), (1280, 720), (1920, 1080))


def cycle_times(width: int, height: int, repeats: int, sample_name: str = "4x4", seed: int = 0) -> dict[str, float]:
    """Medians (s) of capture, detection and the whole cycle over ``repeats`` random drive states,
    and the RMS height error (mm) of those measurements against the ground truth."""
    from metatwin.control.vision.twin_source import ideal_calibration, open_twin_backend

    sample = get_sample(sample_name)
    camera = replace(default_camera(sample), width_px=width, height_px=height)
    cal = ideal_calibration(camera)
    rng = np.random.default_rng(seed)
    capture, detect, cycle, errors = [], [], [], []
    with open_twin_backend(sample, camera, seed) as twin:
        flat = twin.capture()
        ref = make_reference(flat.left, flat.right, cal, sample)
        cmat = twin.network.current_matrix
        for k in range(repeats + 2):
            v = rng.uniform(0.0, 4.0, sample.n_ports)
            peak = float(np.abs(cmat @ v).max())
            twin.apply(v * min(1.0, 0.95 * twin.limits.max_current_ma / peak))
            t0 = time.perf_counter()
            frame = twin.capture()
            t1 = time.perf_counter()
            m = measure(frame.left, frame.right, cal, ref, sample)
            t2 = time.perf_counter()
            if k < 2:  # warm-up: GL buffers, caches
                continue
            capture.append(t1 - t0)
            detect.append(t2 - t1)
            cycle.append(t2 - t0)
            errors.extend((m.dz_mm - frame.truth_dz_mm)[m.valid])
    err = np.asarray(errors)
    return {"cycle_s": statistics.median(cycle), "capture_s": statistics.median(capture),
            "detect_s": statistics.median(detect),
            "dz_rms_error_mm": float(np.sqrt(np.mean(err**2))) if err.size else float("nan")}


def main(json_out: bool = False, repeats: int = 15) -> int:
    figures: dict[str, Any] = {}
    for w, h in RESOLUTIONS:
        t = cycle_times(w, h, repeats)
        tag = f"{w}x{h}"
        figures[f"measure_cycle_{tag}_s"] = t["cycle_s"]
        figures[f"capture_{tag}_s"] = t["capture_s"]
        figures[f"detect_{tag}_s"] = t["detect_s"]
        figures[f"dz_rms_error_{tag}_mm"] = t["dz_rms_error_mm"]
    figures["repeats"] = repeats
    emit_figures(figures, json_out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main("--json" in sys.argv))
