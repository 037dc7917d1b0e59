"""Benchmark of the rig link and of the HIL path (``metatwin bench rig [--json]``, also
``metatwin rig bench [--json] [--n N] [--twin-n N]``).

- Round trip of a ``set`` command on loopback to a server process with emulated chips (client
  check, framing, server check and quantisation, PCA9685 write + read-back through smbus2 and the
  register model, acknowledgement), and of a ``ping`` (framing and TCP only): median and p99, ms.
- Added cost per evaluation (apply + capture) of the HIL path over calling the same plant
  directly: on a trivial plant (the pure overhead, many samples) and on the twin (the real plant,
  the same command sequence both ways; paired per-command differences). The twin part imports
  MuJoCo through ``control`` at run time, only when asked for (``twin_n > 0``); without it the
  rest still runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.backend import Backend, Limits
from rig.client import RigClient
from rig.hil import open_hil
from rig.plants import RecordingPlant
from rig.spawn import start_server


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "min_ms": float(np.min(a)), "n": int(a.size)}


def _commands(n: int, n_ports: int, rng: np.random.Generator) -> list[NDArray[np.float64]]:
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


def _twin_section(sample_name: str, n: int, seed: int) -> dict[str, Any]:
    """Direct twin vs HIL twin: two identical twins see the same ``n`` commands (plus 3 warm-up),
    interleaved command by command so that both share the machine's load at each moment."""
    try:
        from control.plants import open_twin_for
        from control.scenario import build_scenario
    except ImportError as exc:
        return {"skipped": f"the twin is not available ({exc})"}
    scn = build_scenario({"sample": sample_name, "seed": seed}, "rig bench", Path("rig-bench.toml"))
    rng = np.random.default_rng(seed + 1)
    commands = _commands(n + 3, get_n_ports(sample_name), rng)
    direct_s: list[float] = []
    hil_s: list[float] = []
    with open_twin_for(scn, perturbed=False) as direct, open_twin_for(scn, perturbed=False) as plant:
        direct.reset()
        plant.reset()
        with open_hil(plant, sample_name, close_plant=False) as hil:
            for k, v in enumerate(commands):
                for backend, out in ((direct, direct_s), (hil, hil_s)):
                    t0 = time.perf_counter()
                    backend.apply(v)
                    backend.capture()
                    if k >= 3:
                        out.append(time.perf_counter() - t0)
    d, h = _stats_ms(direct_s), _stats_ms(hil_s)
    paired = _stats_ms([b - a for a, b in zip(direct_s, hil_s, strict=True)])
    return {"direct_evaluation": d, "hil_evaluation": h, "hil_minus_direct_paired": paired,
            "hil_added_ms_per_evaluation": paired["median_ms"],
            "hil_over_direct_ratio": h["median_ms"] / d["median_ms"],
            "note": "two identical twins, the same commands, interleaved; HIL volts are 12-bit quantised"}


def get_n_ports(sample_name: str) -> int:
    from twin.samples import get_sample

    return get_sample(sample_name).n_ports


def run_bench(sample_name: str = "4x4", n: int = 500, seed: int = 0, twin_n: int = 0) -> dict[str, Any]:
    """Measure; return a JSON-ready dict (times in ms). ``twin_n`` > 0 adds the twin section."""
    from twin.actuation.network import build_network
    from twin.samples import get_sample

    sample = get_sample(sample_name)
    matrix = build_network(sample).current_matrix
    rng = np.random.default_rng(seed)
    limits = Limits()
    warmup = min(50, n // 5)
    with start_server(sample_name, watchdog_ms=60_000) as server:
        with RigClient(server.host, server.port, matrix, limits) as client:
            cmds = iter(_commands(n + warmup, sample.n_ports, rng))
            set_s = _time(lambda: client.set_volts(next(cmds)), n, warmup)
            ping_s = _time(client.ping, n, warmup)
    commands = _commands(n, sample.n_ports, rng)
    direct = RecordingPlant(sample.n_ports, matrix)
    direct_s = _evaluations(direct, commands, warmup)
    with open_hil(RecordingPlant(sample.n_ports, matrix), sample_name, watchdog_ms=60_000) as hil:
        hil_s = _evaluations(hil, commands, warmup)
    d, h = _stats_ms(direct_s), _stats_ms(hil_s)
    out: dict[str, Any] = {
        "sample": sample_name,
        "loopback_set_rtt": _stats_ms(set_s),
        "loopback_ping_rtt": _stats_ms(ping_s),
        "direct_evaluation": d,
        "hil_evaluation": h,
        "hil_added_ms_per_evaluation": h["median_ms"] - d["median_ms"],
        "note": "evaluation = apply + capture on a trivial plant; HIL adds set + ping round trips",
    }
    if twin_n > 0:
        out["twin"] = _twin_section(sample_name, twin_n, seed)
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


def main(json_out: bool = False, *, n: int = 500, twin_n: int = 30, sample_name: str = "4x4") -> int:
    """``metatwin bench rig [--json]``: print the report (or the JSON); exit code 0."""
    import json
    import sys

    result = run_bench(sample_name, n=n, twin_n=twin_n)
    print(json.dumps(result) if json_out else format_report(result))
    sys.stdout.flush()
    return 0
