"""The sweep's speed-up with workers: ``python -m metatwin.control.sweep.bench [SWEEP.toml]
[--workers 1,2] [--repeat 3] [--engine local|ray] [--set key=value ...] [--json]``.

Runs the whole sweep (default: ``scenarios/sweeps/smoke.toml``) into a fresh temporary folder for
each worker count, ``repeat`` times in turn, and prints the median wall time of each count (the
whole sweep as a user waits for it: checking, the nominal model, every case, the pictures), the
speed-up of each over the first count, and the load average before and after (a shared machine
slows every count alike only on average: compare the medians of one invocation).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["bench_sweep", "main"]

SMOKE = Path(__file__).resolve().parents[2] / "scenarios" / "sweeps" / "smoke.toml"


def bench_sweep(sweep_file: str | Path, workers: tuple[int, ...] = (1, 2), repeat: int = 3,
                engine: str = "local", overrides: dict[str, str] | None = None) -> dict[str, Any]:
    """Median wall seconds of the whole sweep per worker count, and the speed-ups."""
    from metatwin.control.sweep.runner import run_sweep
    from metatwin.control.sweep.spec import load_sweep

    times: dict[int, list[float]] = {w: [] for w in workers}
    load_before = os.getloadavg()
    for _ in range(repeat):
        for w in workers:
            out = Path(tempfile.mkdtemp(prefix="metatwin-sweep-bench-"))
            try:
                t0 = time.perf_counter()
                res = run_sweep(load_sweep(sweep_file, overrides), out / "sweep", engine=engine, workers=w,
                                progress=None)
                times[w].append(time.perf_counter() - t0)
                if res.failed:
                    raise RuntimeError(f"bench: {res.failed} cases failed with {w} workers")
            finally:
                shutil.rmtree(out, ignore_errors=True)
    med = {w: float(np.median(t)) for w, t in times.items()}
    first = workers[0]
    return {"sweep": str(sweep_file), "set": dict(overrides or {}), "engine": engine, "cpus": os.cpu_count(),
            "repeat": repeat,
            "median_s": {str(w): med[w] for w in workers}, "runs_s": {str(w): times[w] for w in workers},
            "speedup_over_first": {str(w): med[first] / med[w] for w in workers},
            "loadavg_1min_before_after": [load_before[0], os.getloadavg()[0]]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m metatwin.control.sweep.bench", description=__doc__.splitlines()[0])
    p.add_argument("sweep", nargs="?", default=str(SMOKE), help="sweep TOML (default: the smoke sweep)")
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated (default 1,2)")
    p.add_argument("--repeat", type=int, default=3, help="runs per count (default 3)")
    p.add_argument("--engine", default="local", choices=("local", "ray"))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key in every case (repeatable)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from metatwin.core.overrides import parse_assignments

    workers = tuple(int(w) for w in args.workers.split(","))
    out = bench_sweep(args.sweep, workers, args.repeat, args.engine, parse_assignments(args.set))
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"sweep {out['sweep']} on {out['engine']}, {out['cpus']} CPUs, {out['repeat']} runs each "
          f"(load {out['loadavg_1min_before_after'][0]:.1f} before, {out['loadavg_1min_before_after'][1]:.1f} after)")
    for w in workers:
        print(f"  {w} workers: median {out['median_s'][str(w)]:.1f} s, speed-up "
              f"{out['speedup_over_first'][str(w)]:.2f}x over {workers[0]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
