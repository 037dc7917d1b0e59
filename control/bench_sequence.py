"""``metatwin bench sequence [--json]``: the twin's motion on a clock (benchmarks, not timed tests).

A smooth schedule of drives (every port swinging by up to 0.5 V about a random feasible drive,
one cycle in 0.2 s, switched at 30 fps) is played on the 4x4 and on the 8x8 with the twin's clock
(:meth:`metatwin.twin.backend.TwinBackend.apply_timed`, :meth:`~metatwin.twin.backend.TwinBackend.advance`):

- ``realtime_factor_<s>``: wall seconds of the dynamics (switches and integration) per second of
  device time, at the twin's time step (``dynamics_corot.MOTION_DT_MS``);
- ``dynamics_error_vs_reference_4x4``: the largest node difference over the schedule between that
  and the converged integrator (the time step halved until two successive halvings agree within
  0.5% of the largest displacement), as a fraction of the largest displacement.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.figures import emit_figures
from metatwin.core.network import random_drive
from metatwin.core.samples import get_sample

__all__ = ["main", "play_schedule", "schedule"]

FPS = 30.0


def schedule(sample_name: str, frames: int, seed: int = 0) -> NDArray[np.float64]:
    """(frames, P) port volts: a random feasible drive with every port swinging sinusoidally by up
    to 0.5 V (random phases), one cycle in 0.2 s, scaled into the current limit."""
    from metatwin.core.network import build_network

    s = get_sample(sample_name)
    a = build_network(s).current_matrix
    rng = np.random.default_rng(seed)
    base = 0.5 * random_drive(rng, a) + 1.0
    phase = rng.uniform(0, 2 * np.pi, s.n_ports)
    t = np.arange(frames) / FPS
    v = np.clip(base[None, :] + 0.5 * np.sin(2 * np.pi * t[:, None] / 0.2 + phase[None, :]), 0.0, 4.0)
    peak = np.abs(v @ a.T).max(axis=1, keepdims=True)
    return np.asarray(v * np.minimum(1.0, 0.95 * 27.5 / peak))


def play_schedule(sample_name: str, volts: NDArray[np.float64], dt_ms: float | None = None) -> tuple[
        NDArray[np.float64], float]:
    """Node displacements (frames, K) (mm) at each capture instant (just before the next switch)
    and the wall time of the dynamics (s)."""
    from metatwin.twin.backend import open_twin
    from metatwin.twin.dynamics_corot import MOTION_DT_MS
    from metatwin.twin.mechanics import SimSpec

    sim = SimSpec(motion_dt_ms=MOTION_DT_MS if dt_ms is None else dt_ms)
    with open_twin(get_sample(sample_name), sim=sim) as twin:
        twin.apply(volts[0])
        out, wall = [], 0.0
        for v in volts:
            t0 = time.perf_counter()
            twin.apply_timed(v)
            twin.advance(1000.0 / FPS)
            wall += time.perf_counter() - t0
            out.append(twin.node_dz_mm())
    return np.asarray(out), wall


def _reference_error(sample_name: str, volts: NDArray[np.float64]) -> dict[str, Any]:
    from metatwin.twin.dynamics_corot import MOTION_DT_MS

    ours, _ = play_schedule(sample_name, volts)
    scale = float(np.abs(ours).max())
    dt = MOTION_DT_MS / 2
    prev, _ = play_schedule(sample_name, volts, dt)
    while dt > MOTION_DT_MS / 32:
        dt /= 2
        finer, _ = play_schedule(sample_name, volts, dt)
        if float(np.abs(finer - prev).max()) < 0.005 * scale:
            break
        prev = finer
    return {"error": float(np.abs(ours - finer).max()) / scale, "reference_dt_ms": dt}


def main(json_out: bool = False, frames: int = 6) -> int:
    figures: dict[str, Any] = {"fps": FPS, "frames": frames}
    for name in ("4x4", "8x8"):
        volts = schedule(name, frames)
        _, wall = play_schedule(name, volts)
        figures[f"realtime_factor_{name}"] = wall / (frames / FPS)
    ref = _reference_error("4x4", schedule("4x4", frames))
    figures["dynamics_error_vs_reference_4x4"] = ref["error"]
    figures["reference_dt_ms"] = ref["reference_dt_ms"]
    emit_figures(figures, json_out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main("--json" in sys.argv))
