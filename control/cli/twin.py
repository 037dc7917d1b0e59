"""``metatwin settle``, ``metatwin network`` and ``metatwin export``."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.core.backend import check_limits
from metatwin.core.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the twin's subcommands to the ``metatwin`` parser."""
    p = sub.add_parser("settle", help="steady state of the twin under port voltages")
    _common(p)
    p.add_argument("--from-flat", action="store_true", help="start from the 0 V state (default: warm)")
    p.add_argument("--save-frames", metavar="DIR",
                   help="also render left.png, right.png, stereo.png (the pair, half size), truth.json")
    p.set_defaults(func=_settle)
    p = sub.add_parser("response", help="time response of the twin to a voltage step")
    _common(p)
    p.add_argument("--from-volts", default=None, help="volts before the step (default all 0)")
    p.add_argument("--duration-ms", type=float, default=150.0)
    p.add_argument("--dt-ms", type=float, default=0.25)
    p.add_argument("--zeta", type=float, default=None, help="damping ratio at the first mode (default 0.3)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="also write DIR/response.json and the rerun recording DIR/response.rrd")
    p.set_defaults(func=_response)
    p = sub.add_parser("network", help="resistor network: node potentials and beam currents")
    _common(p)
    p.set_defaults(func=_network)
    p = sub.add_parser("export", help="write the twin's scene as MJCF for MuJoCo's viewer")
    p.add_argument("--sample", default="4x4")
    p.add_argument("--out", required=True)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--params", default=None, metavar="FILE", help="a fitted twin's parameter file (metatwin identify)")
    p.set_defaults(func=_export)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sample", default="4x4", help="preset: 4x4, 8x8, 2x2-nonlinear, 3x3-optical, 1x8-beams")
    p.add_argument("--volts", default=None, help="comma-separated port volts in port order (default all 0)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override e.g. field.tesla=0.2, pi.young_gpa=3, pi.thickness_um=8")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="a fitted twin's parameter file (metatwin identify); --set goes over it")
    p.add_argument("--json", action="store_true")


def parse_volts(text: str | None, n_ports: int) -> np.ndarray:
    """Parse ``--volts`` (comma-separated) into (n_ports,) volts; one-line errors."""
    if text is None:
        return np.zeros(n_ports)
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--volts: '{text}' is not a comma-separated list of numbers") from None
    if len(vals) != n_ports:
        raise ConfigError(f"--volts: expected {n_ports} port voltages, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError("--volts: every port voltage must be a finite number (got NaN or inf)")
    return np.array(vals)


def _config(args: argparse.Namespace) -> Any:
    from metatwin.twin.config import twin_config

    return twin_config(args.sample, overrides_of(args))


def overrides_of(args: argparse.Namespace) -> dict[str, str]:
    """A twin command's ``--params`` file (its keys as overrides) with its ``--set`` over it."""
    from metatwin.core.overrides import parse_assignments

    base: dict[str, str] = {}
    if getattr(args, "params", None):
        from metatwin.control.identify.paramfile import params_overrides

        base = params_overrides(args.params)
    return {**base, **parse_assignments(args.set)}


def _emit(args: argparse.Namespace, out: dict[str, Any], lines: list[str]) -> None:
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        sys.stdout.write("\n".join(lines) + "\n")


def _settle(args: argparse.Namespace) -> int:
    from metatwin.twin.backend import open_twin

    cfg = _config(args)
    volts = parse_volts(args.volts, cfg.sample.n_ports)
    t0 = time.perf_counter()
    twin = open_twin(cfg.sample, field=cfg.field, perturbation=cfg.perturbation, camera=cfg.camera,
                     sim=cfg.sim)
    build_s = time.perf_counter() - t0
    with twin:
        twin.apply(volts)
        stats = twin.last
        dz = twin.node_dz_mm()
        sol = twin.network.solve(volts)
        if args.save_frames:
            from metatwin.twin.render import save_frames

            frame = twin.capture()
            save_frames(args.save_frames, frame.left, frame.right, {
                "sample": cfg.sample.name, "nodes": list(cfg.sample.node_names),
                "node_dz_mm": dz.tolist(), "node_xyz_mm": twin.node_xyz_mm().tolist(),
                "volts": volts.tolist(),
            })
    out = {
        "sample": cfg.sample.name,
        "nodes": list(cfg.sample.node_names),
        "node_z_mm": [round(float(z), 6) for z in dz],
        "max_current_mA": sol.max_current_ma,
        "max_current_ma": sol.max_current_ma,
        "steps": stats.iterations,
        "settled_by": stats.settled_by,
        "wall_s": stats.wall_s,
        "build_s": build_s,
    }
    if args.params:
        out["params"] = str(args.params)
    lines = [f"{n}  {z:+.4f} mm" for n, z in zip(cfg.sample.node_names, dz, strict=True)]
    how = {"path": "", "snap": ", snapped through a limit point", "descent": ", by the step's overdamped relaxation",
           "dynamics": ", by the damped dynamics of the step"}.get(stats.settled_by, "")
    lines.append(f"max current {sol.max_current_ma:.3f} mA; {stats.iterations} Newton steps in "
                 f"{stats.wall_s * 1e3:.1f} ms{how} (model built in {build_s:.2f} s)")
    _emit(args, out, lines)
    return 0


def _response(args: argparse.Namespace) -> int:
    from metatwin.twin.backend import open_twin
    from metatwin.twin.dynamics import Damping

    cfg = _config(args)
    volts = parse_volts(args.volts, cfg.sample.n_ports)
    before = parse_volts(args.from_volts, cfg.sample.n_ports)
    damping = Damping() if args.zeta is None else Damping(zeta=args.zeta)
    sim = cfg.sim
    twin = open_twin(cfg.sample, field=cfg.field, perturbation=cfg.perturbation, camera=cfg.camera,
                     sim=sim)  # the twin's own network and condensed model (nothing rendered)
    a = twin.network.current_matrix
    for v in (before, volts):
        check_limits(v, twin.limits, a, cfg.sample.n_ports)
    t0 = time.perf_counter()
    r = twin.mechanics.step_response(twin.reduced, a @ before, a @ volts, args.duration_ms, args.dt_ms, damping,
                                     sim.tol_mm)
    out = {
        "sample": cfg.sample.name, "model": sim.model, "nodes": list(cfg.sample.node_names), "zeta": damping.zeta,
        "f1_hz": r.f1_hz, "rise90_ms": r.rise90_ms, "settle5_ms": r.settle5_ms,
        "final_dz_mm": r.final_dz_mm.tolist(), "t_ms": r.t_ms.tolist(),
        "node_dz_mm": r.node_dz_mm.round(6).tolist(), "wall_s": time.perf_counter() - t0,
    }
    if args.params:
        out["params"] = str(args.params)
    lines = [f"{sim.model} model: first mode {r.f1_hz:.1f} Hz, damping ratio {damping.zeta}",
             f"90% rise {r.rise90_ms:.1f} ms, within 5% after {r.settle5_ms:.1f} ms"]
    if not math.isfinite(r.settle5_ms):
        lines.append(_unsettled(r.t_ms, r.node_dz_mm, r.final_dz_mm))
    if args.out:
        from metatwin.control.log import log_response

        folder = Path(args.out)
        folder.mkdir(parents=True, exist_ok=True)
        log_response(folder / "response.rrd", cfg.sample, r.t_ms, r.node_dz_mm, r.final_dz_mm,
                     [f"{cfg.sample.name}: {before.tolist()} V -> {volts.tolist()} V", *lines])
        out["rrd"] = str(folder / "response.rrd")
        (folder / "response.json").write_text(json.dumps(out, indent=1))
        lines.append(f"recording: {out['rrd']}")
    _emit(args, out, lines)
    return 0


def _unsettled(t_ms: Any, dz_mm: Any, final_mm: Any) -> str:
    """Why a response has no settling time: still moving at its end, or at rest elsewhere (in
    another stable state than the quasi-static path's)."""
    amp = float(np.abs(final_mm).max())
    off = float(np.abs(dz_mm[-1] - final_mm).max())
    tail = max(1, len(t_ms) // 10)
    moved = float(np.abs(dz_mm[-1] - dz_mm[-1 - tail]).max())
    why = ("still moving: run longer (--duration-ms)" if moved > 1e-3 * amp else
           "at rest in another stable state than the quasi-static path's (README, Load-path dependence)")
    return (f"after {t_ms[-1]:.1f} ms the nodes are up to {off:.3f} mm ({100 * off / amp:.1f}%) from the quasi-static "
            f"equilibrium and moved {moved:.2g} mm in the last {t_ms[-1] - t_ms[-1 - tail]:.1f} ms: {why}")


def _network(args: argparse.Namespace) -> int:
    from metatwin.core.network import build_network

    cfg = _config(args)
    volts = parse_volts(args.volts, cfg.sample.n_ports)
    net = build_network(cfg.sample, cut=cfg.perturbation.cut)
    sol = net.solve(volts)
    s = cfg.sample
    out = {
        "sample": s.name,
        "ports": [{"name": n, "volts": float(v)} for n, v in zip(s.port_names, volts, strict=True)],
        "nodes": [{"name": n, "volts": float(v)} for n, v in zip(s.node_names, sol.node_volts, strict=True)],
        "beams": [
            {"name": b.name, "from": b.start, "to": b.end, "resistance_ohm": float(r),
             "current_mA": float(i), "open": bool(g == 0.0)}
            for b, r, i, g in zip(s.beams, net.resistance_ohm, sol.beam_current_ma, net.conductance_s,
                                  strict=True)
        ],
        "max_current_mA": sol.max_current_ma,
    }
    lines = [f"{b['name']:>8} {b['from']:>5} -> {b['to']:<5} {b['resistance_ohm']:8.2f} ohm "
             f"{b['current_mA']:+8.3f} mA" for b in out["beams"]]
    lines.append(f"max current {sol.max_current_ma:.3f} mA")
    _emit(args, out, lines)
    return 0


def _textures_to_files(spec: Any, out: Path) -> None:
    """MJCF cannot hold in-memory textures: write each as a PNG beside ``out`` and point to it."""
    import cv2

    for tex in spec.textures:
        if not len(tex.data):
            continue
        img = np.frombuffer(bytes(tex.data), dtype=np.uint8).reshape(tex.height, tex.width, tex.nchannel)
        name = f"{out.stem}_{tex.name}.png"
        path = out.with_name(name)
        if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if tex.nchannel == 3 else img):
            raise OSError(f"cannot write {path}")
        tex.file = name
        tex.data = b""


def _export(args: argparse.Namespace) -> int:
    import mujoco

    from metatwin.twin.config import twin_config
    from metatwin.twin.models.device import build_device
    from metatwin.twin.models.scene import add_scene

    cfg: Any = twin_config(args.sample, overrides_of(args))
    spec, layout = build_device(cfg.sample, cfg.sim.render_ds_mm, cfg.perturbation.cut)
    add_scene(spec, cfg.sample, cfg.camera, layout.node_bodies)
    out = Path(args.out)
    try:
        spec.compile()
        _textures_to_files(spec, out)
        spec.modelfiledir = str(out.parent.resolve())
        out.write_text(spec.to_xml())
    except OSError as exc:
        raise ConfigError(f"--out: cannot write '{args.out}': {exc.strerror or exc}") from None
    mujoco.MjModel.from_xml_path(args.out)  # prove that plain MuJoCo loads it
    print(f"wrote {args.out} ({len(layout.rods)} rods, cameras 'left' and 'right')")
    return 0
