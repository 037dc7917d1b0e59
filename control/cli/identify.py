"""``metatwin identify``: fit the twin's physical parameters to a bench's measurements.

``metatwin identify [SCENARIO] [--sample S] [--backend twin|hil|rig] [--from RUN_DIR] --fit KEY,...
--out twin_params.toml [--set KEY=VALUE ...] [--truth-set KEY=VALUE ...] [--params FILE] [--json]``
measures a probe set (or reads a run folder), fits the keys by nonlinear least squares with the
twin in the loop, prints what the data fix (and the combinations where a parameter alone is not
fixed), and writes the fitted twin as a parameter file for ``--params`` (docs/identify.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from metatwin.core.errors import ConfigError

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``identify`` to the ``metatwin`` parser."""
    p = sub.add_parser("identify", help="fit the twin's physical parameters to measured runs")
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML (default: the sample's defaults; with --from, the run's scenario.json)")
    p.add_argument("--sample", default=None, help="sample preset (default 4x4, or the scenario's)")
    p.add_argument("--backend", default="twin", choices=("twin", "hil", "rig"), help="what the probes drive")
    p.add_argument("--rig", default="", metavar="HOST:PORT", help="rig server address (--backend rig)")
    p.add_argument("--from", dest="from_folder", default="", metavar="RUN_DIR",
                   help="fit a run folder's measured evaluations instead of driving a probe set")
    p.add_argument("--fit", required=True, metavar="KEY,...",
                   help="parameters: field.tesla, field.dx_mm, field.dy_mm, field.dtheta_deg, field.angle_deg, "
                        "pi.young_gpa, pi.thickness_um, perturbation.mass_mg, perturbation.stiffness.<beam> "
                        "(perturbation.stiffness.*: every beam), measurement.scale")
    p.add_argument("--out", required=True, metavar="FILE.toml", help="the fitted twin's parameter file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a scenario key of the nominal twin, e.g. field.model=magnet (repeatable)")
    p.add_argument("--truth-set", action="append", default=[], metavar="KEY=VALUE",
                   help="twin/hil only: a key of the plant twin the fit does not see (a hidden truth)")
    p.add_argument("--params", default=None, metavar="FILE", help="start from an earlier fit's parameter file")
    p.add_argument("--probe-set", default="lsq", choices=("lsq", "sweep", "walk"),
                   help="probe drives: lsq (random over the range), sweep (single ports), walk (small steps)")
    p.add_argument("--probes", type=int, default=12, help="fitted probe drives (default 12)")
    p.add_argument("--heldout", type=int, default=4, help="held-out drives (default 4)")
    p.add_argument("--walk-step-v", type=float, default=0.2, help="walk: step of each port (V, RMS)")
    p.add_argument("--probe-amplitude", type=float, default=1.0,
                   help="random probes this fraction of the way from mid-range to the whole range (default 1)")
    p.add_argument("--frames", type=int, default=1,
                   help="frames measured and averaged a probe (the cameras' noise / sqrt(N); default 1)")
    p.add_argument("--max-drives", type=int, default=40, help="--from: evaluations used at most (default 40)")
    p.add_argument("--noise-mm", type=float, default=0.01,
                   help="the measurement's noise floor for the intervals (mm, default 0.01)")
    p.add_argument("--resolution", action="append", default=[], metavar="KEY=VALUE",
                   help="what 'fixed' means for a key (fit units: relative for log keys)")
    p.add_argument("--max-evaluations", type=int, default=30, help="twin evaluations of the optimiser (default 30)")
    p.add_argument("--f1-hz", type=float, default=None, metavar="HZ",
                   help="the bench's measured first mode at 0 V (Hz): the time response's information")
    p.add_argument("--f1-sigma-hz", type=float, default=0.1, help="its uncertainty, 1 sigma (Hz, default 0.1)")
    p.add_argument("--measure-f1", action="store_true",
                   help="twin/hil: measure the plant twin's own first mode at 0 V")
    p.add_argument("--fanout", default="serial", choices=("serial", "process", "ray"),
                   help="where finite-difference columns run (default serial)")
    p.add_argument("--workers", type=int, default=0, help="--fanout process/ray: workers (0: the cores)")
    p.add_argument("--no-screen", action="store_true",
                   help="keep every fitted beam factor (default: beams that read as intact are fixed at 1 "
                        "and the rest fitted again)")
    p.add_argument("--json", action="store_true", help="print the JSON report")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_identify)


def _scenarios(args: argparse.Namespace) -> tuple[Any, Any, dict[str, Any]]:
    """The nominal scenario, the hidden-truth one (or None) and the truth keys as values."""
    from metatwin.control.config import literal
    from metatwin.control.scenario import build_scenario, load_scenario
    from metatwin.core.overrides import parse_assignments

    sets = parse_assignments(args.set)
    if args.sample is not None:
        sets["sample"] = json.dumps(args.sample)
    if args.params is not None:
        sets["params"] = str(Path(args.params))
    truth = parse_assignments(args.truth_set, source="--truth-set")
    for key in truth:
        if key == "params" or key.startswith(("limits.", "measurement.", "model.", "target.")):
            raise ConfigError(f"--truth-set: '{key}' is not a twin parameter; allowed: field.*, pi.*, au.*, "
                              "serpentine.*, perturbation.*, sim.*")
    source = args.scenario
    if source is None and args.from_folder:
        source = str(Path(args.from_folder) / "scenario.json")
    if source is not None:
        scn = load_scenario(source, sets)
        tscn = load_scenario(source, {**sets, **truth}) if truth else None
    else:
        def build(extra: dict[str, str]) -> Any:
            raw: dict[str, Any] = {"name": "identify"}
            from metatwin.control.config import set_dotted

            params = extra.pop("params", None)
            if params is not None:
                from metatwin.control.identify.paramfile import merge_params

                merge_params(raw, params)
                raw["params"] = params
            for key, text in extra.items():
                set_dotted(raw, key, literal(text), "--set")
            return build_scenario(raw, "--set", Path("identify"))

        scn = build(dict(sets))
        tscn = build({**sets, **truth}) if truth else None
    return scn, tscn, {k: literal(v) for k, v in truth.items()}


def _identify(args: argparse.Namespace) -> int:
    from metatwin.control.identify.session import IdentifyOptions, identify, write_result
    from metatwin.core.overrides import parse_assignments

    if args.truth_set and args.backend == "rig":
        raise ConfigError("--truth-set: the rig's sample is the truth; allowed with --backend twin or hil")
    out = Path(args.out)
    if out.suffix != ".toml":
        raise ConfigError(f"--out {out}: expected a .toml file")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: no such folder {out.parent}")
    res: dict[str, float] = {}
    for key, text in parse_assignments(args.resolution, source="--resolution").items():
        try:
            res[key] = float(text)
        except ValueError:
            raise ConfigError(f"--resolution: {key} got {text!r}; allowed: a number > 0") from None
    scn, tscn, truth = _scenarios(args)
    opts = IdentifyOptions(args.fit, args.backend, args.rig, args.from_folder, args.probe_set, args.probes,
                           args.heldout, args.walk_step_v, args.probe_amplitude, args.noise_mm, args.max_evaluations,
                           res, args.fanout, args.workers, args.max_drives, args.f1_hz, args.f1_sigma_hz,
                           args.measure_f1, args.frames, not args.no_screen)
    result = identify(scn, opts, truth=tscn, truth_values=truth or None,
                      progress=None if args.quiet else sys.stderr)
    write_result(result, out)
    report = {**result.report, "out": str(out)}
    if args.json:
        print(json.dumps(_jsonable(report), indent=1))
    else:
        print("\n".join(_lines(report)))
    return 0


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _lines(rep: dict[str, Any]) -> list[str]:
    lines = [f"{rep['sample']} ({rep['model']}): {rep['source']}; {rep['n_residuals']} heights, "
             f"residual RMS {1e3 * rep['residual_rms_mm']:.2f} um ({rep['evaluations']} evaluations, "
             f"{rep['wall_s']:.1f} s)"]
    if rep["params"]:
        lines.append("identified (value +- 95% half-width):")
        lines += [f"  {k:32s} {p['value']:.6g} +- {p['ci95']:.3g} {p['unit']}" for k, p in rep["params"].items()]
    if rep["combinations"]:
        lines.append("fixed only in combination:")
        for expr, c in rep["combinations"].items():
            ci = f"+- {100 * c['ci95']:.3g}%" if c["ci95_is"] == "relative" else f"+- {c['ci95']:.3g}"
            lines.append(f"  {expr} = {c['value']:.6g} {ci}")
    more = rep["more_combinations"]
    if more["count"]:
        lines.append(f"  and {more['count']} fixed combinations of more than 4 of: {', '.join(more['keys'])}")
    loose = {k: u for k, u in rep["unidentified"].items() if k in rep["free"]}
    if loose:
        lines.append("fixed neither alone nor in a combination:")
        lines += [f"  {k:32s} {u['value']:.6g} +- {u['ci95']:.3g} {u['unit']}" for k, u in loose.items()]
    if rep["gauge"]:
        lines.append(f"gauge: {rep['gauge']['reference']} = 1 ({rep['gauge']['why']})")
    if "screen" in rep:
        lines.append(f"screen: {len(rep['screen']['intact'])} beams read as intact, fixed at 1 "
                     f"(first stage residual RMS {1e3 * rep['screen']['first_stage_residual_rms_mm']:.2f} um)")
    for n in rep["notes"]:
        lines.append(f"note: {n}")
    if "first_mode" in rep:
        f = rep["first_mode"]
        lines.append(f"first mode: measured {f['measured_hz']:.3f} Hz, fitted {f['fitted_hz']:.3f} Hz "
                     f"(the start twin {f['start_hz']:.3f} Hz)")
    held, nom = rep["heldout_max_abs_error"], rep["nominal_heldout_max_abs_error"]
    if held is not None and math.isfinite(held):
        lines.append(f"held-out drives: max |e| {100 * held:.3f}% L fitted, {100 * nom:.3f}% L the start twin")
    lines.append(f"wrote {rep['out']}")
    return lines
