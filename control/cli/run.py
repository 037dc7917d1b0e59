"""Subcommands of ``control``: ``metatwin run`` and the ``metatwin bench`` group.

``metatwin run SCENARIO [--backend twin|hil|rig] [--rig HOST:PORT] [--out DIR] [--json]
[--set key=value ...]`` runs every controller of a scenario and prints the table (or, with
``--json``, the summary) and the path of the run's ``.rrd``. ``metatwin bench control|twin|vision|rig
[--json]`` prints each part's benchmark figures; the parts other than control are imported only
when asked for.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from metatwin.core.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    """Add this package's subcommands to the ``metatwin`` parser."""
    run = sub.add_parser("run", help="run a scenario: model, experiment, hybrid and broyden loops")
    run.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    run.add_argument("--backend", default="twin", choices=("twin", "hil", "rig"),
                     help="what to drive (default: twin)")
    run.add_argument("--rig", default="", metavar="HOST:PORT", help="rig server address (--backend rig)")
    run.add_argument("--rig-key", default=None, metavar="FILE",
                     help="rig key file, the server's --key (--backend rig; same as --set hil.rig_key=FILE)")
    run.add_argument("--rig-ca", default=None, metavar="FILE",
                     help="TLS: the rig server's certificate (--backend rig; same as --set hil.rig_ca=FILE)")
    run.add_argument("--out", default=None, metavar="DIR", help="run folder (default runs/<scenario>-<time>)")
    run.add_argument("--json", action="store_true", help="print the JSON summary instead of the table")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario key, e.g. --set target.shape=saddle (repeatable)")
    run.add_argument("--params", default=None, metavar="FILE",
                     help="a fitted twin's parameter file (metatwin identify): its keys over the scenario's")
    run.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    run.add_argument("--video", default=None, metavar="FILE.mp4",
                     help="a sequence's side-by-side clip: rendered twin | target | error map")
    run.set_defaults(func=_run)

    bench = sub.add_parser("bench", help="benchmarks of each part")
    bsub = bench.add_subparsers(dest="part", required=True)
    for part, help_text in (("control", "model-driven inverse time; --loops: loops to converge"),
                            ("twin", "twin settling and rendering"),
                            ("vision", "stereo measurement"),
                            ("rig", "rig link round trip and HIL overhead"),
                            ("sequence", "the twin's motion on a clock: real-time factor, error vs the converged one")):
        p = bsub.add_parser(part, help=help_text)
        p.add_argument("--json", action="store_true", help="print JSON")
        if part == "control":
            p.add_argument("--loops", action="store_true",
                           help="also run every scenario on the twin (ground truth; minutes)")
            p.add_argument("--scenarios", default="scenarios", help="folder of scenarios for --loops")
        if part == "rig":
            p.add_argument("--n", type=int, default=500, help="commands per measurement (default 500)")
            p.add_argument("--twin-n", type=int, default=30, metavar="N",
                           help="twin evaluations each way for the HIL-over-twin cost (0: skip; default 30)")
            p.add_argument("--sample", default="4x4", help="sample preset (default 4x4)")
            p.add_argument("--rig", default="", metavar="HOST:PORT",
                           help="time the link on this running server instead of a loopback one")
            p.add_argument("--rig-key", default=None, metavar="FILE", help="with --rig: the rig key file")
            p.add_argument("--rig-ca", default=None, metavar="FILE", help="with --rig: TLS, the server's certificate")
        p.set_defaults(func=_bench)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from metatwin.control.report import format_table
    from metatwin.control.run import run_scenario
    from metatwin.control.scenario import load_scenario
    from metatwin.core.overrides import parse_assignments

    sets = parse_assignments(args.set)
    for key, value in (("hil.rig_key", args.rig_key), ("hil.rig_ca", args.rig_ca)):
        if value is not None:
            sets[key] = json.dumps(value)  # a TOML string, whatever the path looks like
    if args.params is not None:
        sets["params"] = args.params
    scn = load_scenario(args.scenario, sets)
    out = run_scenario(scn, backend=args.backend, rig_address=args.rig,
                       out_dir=Path(args.out) if args.out else None,
                       progress=None if args.quiet else sys.stderr, pause=ask_operator,
                       video=Path(args.video) if args.video else None)
    if args.json:
        print(json.dumps({**out.summary, "rrd": str(out.rrd)}, indent=1))
    elif "tracking" in out.summary:
        t = out.summary["tracking"]
        print(f"tracking ({t['controller']}): {t['frames']} frames of {', '.join(t['gestures'])}; max |e| "
              f"{100 * t['max_abs_error']:.2f}% L, RMS {100 * t['rms_error']:.2f}% L, at most "
              f"{t['max_iterations']} iterations a frame after the rest pose, "
              f"{t['mean_wall_s_per_frame']:.2f} s a frame")
        print(f"recording: {out.rrd}")
    elif "sequence" in out.summary:
        q = out.summary["sequence"]
        print(f"sequence ({q['generator']}, {q['mode']}): {q['frames']} frames at {q['fps']:g} fps, "
              f"{q['device_s']:.2f} s of device time")
        print(f"  played max |e| {100 * q['max_abs_error']:.2f}% L (worst frame {q['worst_frame']}), RMS "
              f"{100 * q['rms_error']:.2f}% L, lag {q['lag_ms']:.0f} ms; dynamics {q['realtime_factor']:.1f} s "
              "of wall time a device second")
        worst = max(out.summary["frames"], key=lambda f: f["best_feasible_max_error"])
        print(f"  hardest frame to reach: t = {worst['t_s']:.3f} s, best feasible max |e| "
              f"{100 * worst['best_feasible_max_error']:.2f}% L")
        if "video" in q:
            print(f"video: {q['video']}")
        print(f"recording: {out.rrd}")
        return 0
    else:
        print(format_table(out.summary["controllers"]))
        if "model" in out.summary:
            print(f"model-driven inverse: {out.summary['model']['message']}")
        print(f"recording: {out.rrd}")
    return 0


def ask_operator(step: str) -> None:
    """Wait for the operator to make ``step`` on the rig (Enter on stdin); no answer aborts."""
    print(f"rig: the reference and C are taken on the intact sample. Now {step}; then press Enter "
          "(Ctrl-C aborts; the device stays at 0 V).", file=sys.stderr, flush=True)
    try:
        input()
    except EOFError:
        raise ConfigError("rig: the run waits for the operator's perturbation and stdin gave no answer; "
                          "run it from a terminal") from None


BENCH_MODULES = {"control": "metatwin.control.bench", "twin": "metatwin.twin.bench",
                 "vision": "metatwin.control.vision.bench", "rig": "metatwin.control.bench_rig",
                 "sequence": "metatwin.control.bench_sequence"}


def _bench(args: argparse.Namespace) -> int:
    module_name = BENCH_MODULES[args.part]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"bench {args.part}: {module_name} is not available yet ({exc})") from None
    if args.part == "control":
        return int(module.main(args.json, loops=args.loops, scenarios=args.scenarios))
    if args.part == "rig":
        if args.n < 20:
            raise ConfigError(f"--n must be at least 20, got {args.n}")
        if args.twin_n < 0:
            raise ConfigError(f"--twin-n must be >= 0, got {args.twin_n}")
        return int(module.main(args.json, n=args.n, twin_n=args.twin_n, sample_name=args.sample, rig=args.rig,
                               rig_key=args.rig_key, rig_ca=args.rig_ca))
    if not hasattr(module, "main"):
        raise ConfigError(f"bench {args.part}: {module_name} has no main(json) entry point")
    return int(module.main(args.json))
