"""``metatwin sweep SWEEP.toml [--engine local|ray] [--address ADDR] [--workers N] [--out DIR]
[--resume] [--json] [--quiet] [--set key=value ...]``: run a parameter sweep (docs/sweeps.md).

Prints a progress bar on stderr, then one line per controller (the spread of its max |e| over
the done cases) and the folder's paths; with ``--json``, ``{cases, ran, skipped, failed}``.
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``metatwin sweep`` to the ``metatwin`` parser."""
    p = sub.add_parser("sweep", help="a parameter sweep: many cases of one scenario, locally or on Ray")
    p.add_argument("sweep", help="sweep TOML file (see scenarios/sweeps/)")
    p.add_argument("--engine", default="local", choices=("local", "ray"),
                   help="local: worker processes on this machine (default); ray: Ray tasks")
    p.add_argument("--address", default="", metavar="ADDR",
                   help="Ray cluster to join (e.g. 10.0.0.1:6379 or auto); default: start a local Ray")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="cases at once (default: the CPU count; with --address: every case, "
                        "spread over the cluster's CPUs)")
    p.add_argument("--out", default=None, metavar="DIR", help="sweep folder (default runs/sweep-<name>)")
    p.add_argument("--resume", action="store_true", help="finish the sweep in DIR: run only its missing cases")
    p.add_argument("--json", action="store_true", help="print {cases, ran, skipped, failed} as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key in every case (repeatable)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="a fitted twin's parameter file (metatwin identify) under every case's keys")
    p.set_defaults(func=_sweep)


def _sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from metatwin.control.sweep.runner import case_entries, run_sweep
    from metatwin.control.sweep.spec import load_sweep
    from metatwin.core.overrides import parse_assignments

    sets = parse_assignments(args.set)
    if args.params is not None:  # every case's scenario merges it (metatwin.control.scenario)
        sets["params"] = json.dumps(str(Path(args.params).resolve()))
    spec = load_sweep(args.sweep, sets)
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{spec.name}"
    res = run_sweep(spec, out, engine=args.engine, workers=args.workers, address=args.address,
                    resume=args.resume, progress=None if args.quiet else sys.stderr)
    if args.json:
        print(json.dumps({"cases": case_entries(res), "ran": res.ran, "skipped": res.skipped,
                          "failed": res.failed}, indent=1))
        return 0
    print(f"sweep {spec.name}: {len(res.cases)} cases, {res.ran} ran, {res.skipped} found finished, "
          f"{res.failed} failed")
    for ctl in res.controllers:
        vals = np.array([r[f"metrics.{ctl}.max_abs_error"] for r in res.rows.values()
                         if r.get("status") == "done" and r.get(f"metrics.{ctl}.max_abs_error") is not None],
                        dtype=float)
        if vals.size:
            q = 100 * np.percentile(vals, [0, 50, 100])
            print(f"  {ctl:<11} max |e| % L: min {q[0]:.2f}, median {q[1]:.2f}, max {q[2]:.2f}")
    print(f"results: {res.folder / 'results.parquet'}")
    for p in res.plots:
        print(f"plot: {p}")
    if res.rrd is not None:
        print(f"recording: {res.rrd}")
    return 0
