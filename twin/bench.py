"""``metatwin bench twin``: medians of the fast model's settle times (this machine)."""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from control.figures import emit_figures
from twin.actuation.field import FieldSpec
from twin.actuation.network import build_network
from twin.samples import get_sample
from twin.statics.solver import TangentCache, build_reduced, solve_static


def _times(name: str, repeats: int, rng: np.random.Generator) -> tuple[float, float]:
    sample = get_sample(name)
    red = build_reduced(sample, FieldSpec())
    net = build_network(sample)
    flat, warm = [], []
    for _ in range(repeats):
        cache = TangentCache()  # as a twin backend keeps it between settles
        v = rng.uniform(0.0, 4.0, sample.n_ports)
        i = net.current_matrix @ v
        i *= min(1.0, 27.5 / float(np.abs(i).max()))
        t0 = time.perf_counter()
        res = solve_static(red, i, cache=cache)
        flat.append(time.perf_counter() - t0)
        dv = rng.uniform(-0.1, 0.1, sample.n_ports)  # a small voltage change
        t0 = time.perf_counter()
        solve_static(red, i + net.current_matrix @ dv, res.q, cache=cache)
        warm.append(time.perf_counter() - t0)
    return statistics.median(flat), statistics.median(warm)


def main(json_out: bool = False, repeats: int = 15) -> int:
    rng = np.random.default_rng(0)
    f4, w4 = _times("4x4", repeats, rng)
    f8, w8 = _times("8x8", max(5, repeats // 3), rng)
    out = {
        "settle_warm_4x4_s": w4,
        "settle_flat_4x4_s": f4,
        "settle_warm_8x8_s": w8,
        "settle_flat_8x8_s": f8,
        "ratio_8x8_over_4x4": w8 / w4,
        "ratio_8x8_over_4x4_flat": f8 / f4,
    }
    emit_figures(out, json_out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main("--json" in sys.argv))
