"""Benchmark of the rig link and of the HIL path (``metatwin bench rig [--json] [--n N]``).

- Round trip of a ``set`` command on loopback to a server process with emulated chips (client
  check, framing, server check and quantisation, PCA9685 write + read-back through smbus2 and the
  register model, acknowledgement), and of a ``ping`` (framing and TCP only): median and p99, ms.
- Added cost per evaluation (apply + capture) of the HIL path over calling the same plant
  directly: on a trivial plant (the pure overhead, many samples) and on the twin (the real plant,
  the same command sequence both ways; paired per-command differences). The twin part lives in
  :mod:`metatwin.control.bench_rig`, which adds it to this module's result under ``twin``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Backend, Limits
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig.client import RigClient
from metatwin.rig.hil import open_hil
from metatwin.rig.plants import RecordingPlant
from metatwin.rig.spawn import start_server


def stats_ms(samples_s: list[float]) -> dict[str, float]:
    """Median, 99th percentile and minimum of ``samples_s`` (s), in ms."""
    a = np.asarray(samples_s) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "min_ms": float(np.min(a)), "n": int(a.size)}


def drive_commands(n: int, n_ports: int, rng: np.random.Generator) -> list[NDArray[np.float64]]:
    """``n`` random small drives (0-0.5 V on every port: within any sample's current limit)."""
    return [rng.uniform(0.0, 0.5, n_ports) for _ in range(n)]


def _time(fn: Callable[[], Any], n: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _evaluations(backend: Backend, commands: list[NDArray[np.float64]], warmup: int) -> list[float]:
    it = iter(commands * 2)

    def one() -> None:
        backend.apply(next(it))
        backend.capture()

    return _time(one, len(commands) - warmup, warmup)


def run_bench(sample_name: str = "4x4", n: int = 500, seed: int = 0) -> dict[str, Any]:
    """Measure the link and the HIL path on a trivial plant; return a JSON-ready dict (times in ms)."""
    sample = get_sample(sample_name)
    matrix = build_network(sample).current_matrix
    rng = np.random.default_rng(seed)
    limits = Limits()
    warmup = min(50, n // 5)
    with start_server(sample_name, watchdog_ms=60_000) as server:
        with RigClient(server.host, server.port, matrix, limits) as client:
            cmds = iter(drive_commands(n + warmup, sample.n_ports, rng))
            set_s = _time(lambda: client.set_volts(next(cmds)), n, warmup)
            ping_s = _time(client.ping, n, warmup)
    commands = drive_commands(n, sample.n_ports, rng)
    direct = RecordingPlant(sample.n_ports, matrix)
    direct_s = _evaluations(direct, commands, warmup)
    with open_hil(RecordingPlant(sample.n_ports, matrix), sample_name, watchdog_ms=60_000) as hil:
        hil_s = _evaluations(hil, commands, warmup)
    d, h = stats_ms(direct_s), stats_ms(hil_s)
    out: dict[str, Any] = {
        "sample": sample_name,
        "loopback_set_rtt": stats_ms(set_s),
        "loopback_ping_rtt": stats_ms(ping_s),
        "direct_evaluation": d,
        "hil_evaluation": h,
        "hil_added_ms_per_evaluation": h["median_ms"] - d["median_ms"],
        "note": "evaluation = apply + capture on a trivial plant; HIL adds set + ping round trips",
    }
    return out


def format_report(result: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`run_bench` result."""
    s, p = result["loopback_set_rtt"], result["loopback_ping_rtt"]
    d, h = result["direct_evaluation"], result["hil_evaluation"]
    lines = [
        f"rig bench ({result['sample']}, loopback, emulated PCA9685)",
        f"  set-voltages round trip: median {s['median_ms']:.3f} ms, p99 {s['p99_ms']:.3f} ms (n={s['n']})",
        f"  ping round trip:         median {p['median_ms']:.3f} ms, p99 {p['p99_ms']:.3f} ms",
        f"  trivial plant, direct:   median {d['median_ms']:.4f} ms per evaluation",
        f"  trivial plant, HIL:      median {h['median_ms']:.3f} ms, p99 {h['p99_ms']:.3f} ms",
        f"  HIL added per evaluation (trivial plant): {result['hil_added_ms_per_evaluation']:.3f} ms",
    ]
    twin = result.get("twin")
    if twin and "skipped" in twin:
        lines.append(f"  twin: skipped ({twin['skipped']})")
    elif twin:
        td, th, tp = twin["direct_evaluation"], twin["hil_evaluation"], twin["hil_minus_direct_paired"]
        lines += [
            f"  twin, direct:            median {td['median_ms']:.1f} ms per evaluation (n={td['n']})",
            f"  twin, HIL:               median {th['median_ms']:.1f} ms (x{twin['hil_over_direct_ratio']:.3f})",
            f"  HIL added per evaluation (twin, paired): median {tp['median_ms']:.2f} ms, p99 {tp['p99_ms']:.2f} ms",
        ]
    return "\n".join(lines)
