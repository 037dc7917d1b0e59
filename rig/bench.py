"""Benchmark of the rig link and of the HIL path (``metatwin bench rig [--json] [--n N]``).

- Round trip of a ``set`` command on loopback to a server process with emulated chips (client
  check, framing, server check and quantisation, PCA9685 write + read-back through smbus2 and the
  register model, acknowledgement), and of a ``ping`` (framing and TCP only): median and p99, ms;
  or the same against a running server (``address``, with its key and TLS context).
- The opening of a connection: TCP connect, challenge, hello with its HMAC proof, welcome with
  the server's proof (and the TLS handshake where the link has TLS), as a monitor.
- Added cost per evaluation (apply + capture) of the HIL path over calling the same plant
  directly: on a trivial plant (the pure overhead, many samples) and on the twin (the real plant,
  the same command sequence both ways; paired per-command differences). The twin part lives in
  :mod:`metatwin.control.bench_rig`, which adds it to this module's result under ``twin``.
"""

from __future__ import annotations

import ssl
import subprocess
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


def _link(host: str, port: int, key: bytes | None, tls: ssl.SSLContext | None, matrix: NDArray[np.float64],
          n_ports: int, n: int, warmup: int, rng: np.random.Generator) -> tuple[list[float], ...]:
    limits = Limits()
    with RigClient(host, port, matrix, limits, key=key, tls=tls) as client:
        cmds = iter(drive_commands(n + warmup, n_ports, rng))
        set_s = _time(lambda: client.set_volts(next(cmds)), n, warmup)
        ping_s = _time(client.ping, n, warmup)
        client.safe()
        n_open = max(10, n // 10)
        open_s = _time(lambda: RigClient(host, port, matrix, limits, role="monitor", key=key, tls=tls).close(),
                       n_open, min(5, n_open // 5))
    return set_s, ping_s, open_s


def run_bench(sample_name: str = "4x4", n: int = 500, seed: int = 0, *, address: tuple[str, int] | None = None,
              key: bytes | None = None, tls: ssl.SSLContext | None = None) -> dict[str, Any]:
    """Measure the link and the HIL path on a trivial plant; return a JSON-ready dict (times in ms).

    ``address``: time the link on that running server (with ``key`` and ``tls``; it drives random
    0-0.5 V commands, then the safe state) instead of a loopback server process with a fresh key."""
    sample = get_sample(sample_name)
    matrix = build_network(sample).current_matrix
    rng = np.random.default_rng(seed)
    warmup = min(50, n // 5)
    if address is None:
        # the server logs a line per connection: not on the report
        with start_server(sample_name, watchdog_ms=60_000, stderr=subprocess.DEVNULL) as server:
            set_s, ping_s, open_s = _link(server.host, server.port, server.key, None, matrix, sample.n_ports, n,
                                          warmup, rng)
        where = "loopback, emulated PCA9685, key"
    else:
        set_s, ping_s, open_s = _link(*address, key, tls, matrix, sample.n_ports, n, warmup, rng)
        where = f"{address[0]}:{address[1]}{', key' if key is not None else ''}{', TLS' if tls is not None else ''}"
    commands = drive_commands(n, sample.n_ports, rng)
    direct = RecordingPlant(sample.n_ports, matrix)
    direct_s = _evaluations(direct, commands, warmup)
    with open_hil(RecordingPlant(sample.n_ports, matrix), sample_name, watchdog_ms=60_000) as hil:
        hil_s = _evaluations(hil, commands, warmup)
    d, h = stats_ms(direct_s), stats_ms(hil_s)
    out: dict[str, Any] = {
        "sample": sample_name,
        "link": where,
        "loopback_set_rtt": stats_ms(set_s),
        "loopback_ping_rtt": stats_ms(ping_s),
        "connection_open": stats_ms(open_s),
        "direct_evaluation": d,
        "hil_evaluation": h,
        "hil_added_ms_per_evaluation": h["median_ms"] - d["median_ms"],
        "note": "evaluation = apply + capture on a trivial plant; HIL adds set + ping round trips",
    }
    return out


def format_report(result: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`run_bench` result."""
    s, p, o = result["loopback_set_rtt"], result["loopback_ping_rtt"], result["connection_open"]
    d, h = result["direct_evaluation"], result["hil_evaluation"]
    lines = [
        f"rig bench ({result['sample']}, {result['link']})",
        f"  set-voltages round trip: median {s['median_ms']:.3f} ms, p99 {s['p99_ms']:.3f} ms (n={s['n']})",
        f"  ping round trip:         median {p['median_ms']:.3f} ms, p99 {p['p99_ms']:.3f} ms",
        f"  connection open (connect, challenge, hello, welcome): median {o['median_ms']:.3f} ms (n={o['n']})",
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
