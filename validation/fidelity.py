"""``python -m validation.fidelity``: the fast model against the fine reference data, and its linearity.

Prints the figures the README quotes in "Where they disagree" and "Linearity":

- one ``1x8-beams`` beam (row 3, no gravity): the fast model's midpoint height at the reference
  currents, from flat and warm (continuation in current), against ``validation/data/fine_reference.json``;
- the ``2x2-nonlinear`` mesh (gravity on, and off): node heights against
  ``validation/data/fine_reference_2x2.json``;
- the same beam and the 2x2 against the static solve of the fine rods at several resolutions
  (``validation/data/fine_static.json``, ``validation.reference_static``), with the corotational model at
  its pieces and at 0.175 mm;
- linearity: C by least squares on 60 random drives within the limits, max and RMS error of
  u = C V on 30 others, as fractions of L, for the 4x4 and the 2x2;
- the corotational 2x2's stiffening: its largest node height with the W and N ports at 4 s V;
- the corotational model along the load paths of the fine path checks, its path spreads, its
  node compliances, where its damped step responses to the slack 2x2 drive come to rest, and the
  first modes of the flat samples against the linear frame mesh.

``--chord-eps`` / ``--chord-post-ratio`` select the chord law (default: exact; the softening law
of the README is ``--chord-eps 0.0027 --chord-post-ratio 0.001``). The same beam and mesh cases
are solved by the corotational model (``sim.model=corot``) with pieces of ``--piece-mm`` and of
half that (its convergence); ``--no-corot`` leaves them out.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import DeviceError
from metatwin.core.network import build_network, random_drive
from metatwin.core.samples import Sample, get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics import corot_solver
from metatwin.twin.statics.chord import ChordLaw
from metatwin.twin.statics.solver import TangentCache, build_reduced, solve_static

DATA = Path(__file__).resolve().parent / "data"


def beam_currents_for(sample: Sample, chain: str, current_ma: float) -> NDArray[np.float64]:
    """Currents (mA) with ``current_ma`` along every segment of one row/column chain, 0 elsewhere."""
    return np.array([current_ma if b.name.split(".")[0] == chain else 0.0 for b in sample.beams])


def _model(s: Sample, gravity: bool, law: ChordLaw | None, piece_mm: float | None) -> tuple[Any, Any]:
    """The superelement model (``piece_mm`` None) or the corotational one, and its solver."""
    if piece_mm is None:
        return build_reduced(s, FieldSpec(), gravity=gravity, chord_law=law), solve_static
    return corot_solver.build_corot(s, FieldSpec(), gravity=gravity, piece_mm=piece_mm), corot_solver.solve_static


def fast_beam(currents_ma: list[float], law: ChordLaw | None = None, warm: bool = False,
              piece_mm: float | None = None) -> dict[float, float]:
    """Midpoint height (mm) of the ``1x8-beams`` row-3 beam, no gravity, per current (mA); with
    ``warm`` each solve starts from the previous one, in the order given (a load path).
    ``piece_mm``: use the corotational model with pieces of that length."""
    s = get_sample("1x8-beams")
    red, solve = _model(s, False, law, piece_mm)
    k = s.node_names.index("n3_0")
    out: dict[float, float] = {}
    q = None
    for i in currents_ma:
        res = solve(red, beam_currents_for(s, "row3", i), q if warm else None)
        q = res.q
        out[i] = float(res.q[red.node_dof[k, 2]])
    return out


#: the warm load path: the reference currents with two more steps between them
WARM_PATH_MA = [0.05, 0.5, 1.0, 5.0, 13.75, 27.5]


def fast_mesh(sample_name: str, volts: list[list[float]], law: ChordLaw | None = None,
              gravity: bool = True, piece_mm: float | None = None) -> list[NDArray[np.float64]]:
    """Node heights (mm) relative to the 0 V state, per port-voltage vector (each solved from the
    0 V state)."""
    s = get_sample(sample_name)
    red, solve = _model(s, gravity, law, piece_mm)
    a = build_network(s).current_matrix
    q0 = solve(red, np.zeros(len(s.beams))).q
    nodes = red.node_dof[:, 2]
    return [solve(red, a @ np.asarray(v, dtype=float), q0).q[nodes] - q0[nodes] for v in volts]


def linearity(sample_name: str, law: ChordLaw | None = None, n_fit: int = 60, n_test: int = 30,
              seed: int = 0, piece_mm: float | None = None) -> dict[str, float]:
    """Max and RMS error (fractions of L) of the least-squares u = C V on held-out random drives."""
    s = get_sample(sample_name)
    rng = np.random.default_rng(seed)
    red, solve = _model(s, True, law, piece_mm)
    a = build_network(s).current_matrix
    cache = TangentCache()
    q0 = solve(red, np.zeros(len(s.beams)), cache=cache).q
    nodes = red.node_dof[:, 2]
    x: list[NDArray[np.float64]] = []
    u: list[NDArray[np.float64]] = []
    failed = 0
    while len(x) < n_fit + n_test and failed < n_fit:
        v = random_drive(rng, a)
        try:
            u.append(solve(red, a @ v, q0, cache=cache).q[nodes] - q0[nodes])
        except DeviceError:  # only with a softening chord law: its Newton can stall
            failed += 1
            continue
        x.append(v)
    if len(x) < n_fit + n_test:
        raise DeviceError(f"linearity: {failed} of the random drives did not settle")
    xa, ua = np.array(x), np.array(u)
    c, *_ = np.linalg.lstsq(xa[:n_fit], ua[:n_fit], rcond=None)
    e = (xa[n_fit:] @ c - ua[n_fit:]) / s.sample.length_mm
    return {"max_abs_error": float(np.abs(e).max()), "rms_error": float(np.sqrt(np.mean(e**2))),
            "max_abs_u_over_l": float(np.abs(ua).max() / s.sample.length_mm), "unsettled_drives": failed}


#: a 2x2 drive that leaves segments slack (one row and one column driven): several stable states
SLACK_DRIVE_2X2 = (3.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0)

#: the drive scales of :func:`response_curve`: the ports given at 4 s V, the others at 0 V
CURVE_SCALES = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def response_curve(sample_name: str, sides: str = "WN", scales: tuple[float, ...] = CURVE_SCALES,
                   piece_mm: float = corot_solver.PIECE_MM) -> list[dict[str, float]]:
    """The corotational model's largest node height (mm, from the 0 V state) with every port of
    ``sides`` (e.g. ``"WN"``: all W and N ports) at 4 s V and the rest at 0 V, along the scales in
    order (warm starts), with the largest beam current (mA): the stiffening of a sample."""
    s = get_sample(sample_name)
    red, solve = _model(s, True, None, piece_mm)
    a = build_network(s).current_matrix
    direction = np.array([4.0 if name[0] in sides else 0.0 for name in s.port_names])
    q0 = solve(red, np.zeros(len(s.beams))).q
    nodes = red.node_dof[:, 2]
    q, out = q0, []
    for sc in scales:
        i = a @ (sc * direction)
        q = solve(red, i, q).q
        u = float(np.abs(q[nodes] - q0[nodes]).max())
        out.append({"scale": sc, "max_current_ma": float(np.abs(i).max()), "max_u_mm": u, "u_per_scale_mm": u / sc})
    return out


def path_spread(sample_name: str, volts: list[float], n_paths: int = 6, seed: int = 0,
                piece_mm: float = corot_solver.PIECE_MM) -> dict[str, float]:
    """Largest spread (mm, and fraction of the largest node displacement) of the corotational
    model's node heights under ``volts`` reached from the 0 V state directly and via ``n_paths``
    random drives (warm starts): zero for a model with one equilibrium."""
    s = get_sample(sample_name)
    red, solve = _model(s, True, None, piece_mm)
    a = build_network(s).current_matrix
    rng = np.random.default_rng(seed)
    q0 = solve(red, np.zeros(len(s.beams))).q
    nodes = red.node_dof[:, 2]
    target = a @ np.asarray(volts, dtype=float)
    ends = [solve(red, target, q0).q[nodes]]
    for _ in range(n_paths):
        v = random_drive(rng, a)
        ends.append(solve(red, target, solve(red, a @ v, q0).q).q[nodes])
    z = np.array(ends) - q0[nodes]
    spread = float((z.max(axis=0) - z.min(axis=0)).max())
    return {"spread_mm": spread, "spread_over_max_u": spread / float(np.abs(z).max())}


@dataclass(frozen=True)
class PathSpec:
    """The load paths of the fine reference's path check (``validation.reference.path_cases``): to
    ``target_volts`` from the 0 V state (``direct``), and from the state under a random drive
    (the ``via_index``-th :func:`random_drive` of ``default_rng(via_seed)``) in one step
    (``via_step``) or in ``ramp_steps`` equal steps of the currents (``via_ramp``)."""

    sample: str = "2x2-nonlinear"
    target_volts: tuple[float, ...] = SLACK_DRIVE_2X2
    via_seed: int = 0
    via_index: int = 2
    ramp_steps: int = 8

    def target_currents(self) -> NDArray[np.float64]:
        """The beam currents (mA) under ``target_volts``."""
        return np.asarray(build_network(get_sample(self.sample)).current_matrix @ np.asarray(self.target_volts, float))

    def currents(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                list[NDArray[np.float64]]]:
        """The via drive's volts, its beam currents (mA), the target's, and the ramp's."""
        a = build_network(get_sample(self.sample)).current_matrix
        rng = np.random.default_rng(self.via_seed)
        via = [random_drive(rng, a) for _ in range(self.via_index + 1)][self.via_index]
        i_via, i_target = a @ via, self.target_currents()
        n = self.ramp_steps
        return via, i_via, i_target, [i_via + (i_target - i_via) * k / n for k in range(1, n + 1)]


def corot_paths(spec: PathSpec, piece_mm: float = corot_solver.PIECE_MM) -> dict[str, NDArray[np.float64]]:
    """The corotational model's node heights (mm, from its 0 V state) at the ends of the paths of
    ``spec`` (warm settles: each solve starts from the last), and under the via drive (``via``)."""
    s = get_sample(spec.sample)
    red, solve = _model(s, True, None, piece_mm)
    _, i_via, i_target, ramp = spec.currents()
    nodes = red.node_dof[:, 2]
    q0 = solve(red, np.zeros(len(s.beams))).q
    q_via = solve(red, i_via, q0).q
    q = q_via
    for i in ramp:
        q = solve(red, i, q).q
    ends = {"direct": solve(red, i_target, q0).q, "via_step": solve(red, i_target, q_via).q, "via_ramp": q,
            "via": q_via}
    return {k: np.asarray(v[nodes] - q0[nodes]) for k, v in ends.items()}


def corot_step_ends(spec: PathSpec, zetas: tuple[float, ...] = (0.3, 0.1), duration_ms: float = 300.0,
                    dt_ms: float = 0.25, piece_mm: float = corot_solver.PIECE_MM) -> list[dict[str, Any]]:
    """Where the corotational model's *damped time response* to a sudden step to the target
    comes to rest (``metatwin.twin.dynamics_corot``), from the 0 V state (``direct``) and from the via
    drive's state (``via_step``), for each damping ratio: node heights (mm, from the 0 V state)
    after ``duration_ms``, and how far they moved over its last 10 ms (mm)."""
    from metatwin.twin.dynamics import Damping
    from metatwin.twin.dynamics_corot import damped_step

    s = get_sample(spec.sample)
    red, solve = _model(s, True, None, piece_mm)
    _, i_via, i_target, _ = spec.currents()
    nodes = red.node_dof[:, 2]
    zero = np.zeros(len(s.beams))
    q_rest = solve(red, zero).q
    n_steps, last = round(duration_ms / dt_ms), round(10.0 / dt_ms)
    out = []
    for path, i_from in (("direct", zero), ("via_step", i_via)):
        q0 = q_rest if path == "direct" else solve(red, i_from, q_rest).q
        for zeta in zetas:
            dz, _ = damped_step(red, q0, i_from, i_target, Damping(zeta=zeta), dt_ms, n_steps)
            out.append({"path": path, "zeta": zeta, "end_mm": (dz[-1] + q0[nodes] - q_rest[nodes]).tolist(),
                        "last_10ms_mm": float(np.abs(dz[-1] - dz[-1 - last]).max())})
    return out


def first_modes(sample_name: str) -> dict[str, float]:
    """First natural frequencies (Hz) of the flat, unloaded sample without gravity: the fine
    linear frame mesh with its own vertex masses at ds 0.1 and 0.05 mm (the reference), the
    corotational model with its lumped masses, the superelements with their Guyan mass."""
    from metatwin.twin.dynamics import first_frequency_hz as superelement_f1
    from metatwin.twin.dynamics_corot import first_frequency_hz as corot_f1
    from metatwin.twin.dynamics_corot import lumped_mass_mg
    from metatwin.twin.statics.linear_mesh import linear_first_frequency_hz
    from metatwin.twin.statics.solver import Assembler, element_loads

    s = get_sample(sample_name)
    zero = np.zeros(len(s.beams))
    red = corot_solver.build_corot(s, FieldSpec(), gravity=False)
    asm = corot_solver.Assembler(red, corot_solver.element_loads(red, zero))
    sup = build_reduced(s, FieldSpec(), gravity=False)
    return {"linear_ds0.1_hz": linear_first_frequency_hz(s, ds_mm=0.1),
            "linear_ds0.05_hz": linear_first_frequency_hz(s, ds_mm=0.05),
            "corot_hz": corot_f1(asm, asm.terms(np.zeros(red.n_dof))[2], lumped_mass_mg(red)),
            "superelement_hz": superelement_f1(sup, Assembler(sup, element_loads(sup, zero)).terms(
                np.zeros(sup.n_dof))[2])}


def node_compliance(sample_name: str, volts: list[float], via_volts: list[float] | None = None) -> dict[str, Any]:
    """How firmly the corotational model's equilibrium holds its nodes: under ``volts`` (settled
    from the 0 V state, or via ``via_volts``), each node's height change per unit vertical force
    on it (``compliance_mm_per_mn``, the diagonal of the tangent's inverse) and the force that
    moves it by 1% of the largest node displacement (``force_for_1pct_nn``, nN): what an
    equilibrium "within 1%" asks of every load the model leaves out or approximates."""
    s = get_sample(sample_name)
    red, solve = _model(s, True, None, corot_solver.PIECE_MM)
    a = build_network(s).current_matrix
    current = a @ np.asarray(volts, dtype=float)
    nodes = red.node_dof[:, 2]
    q0 = solve(red, np.zeros(len(s.beams))).q
    start = q0 if via_volts is None else solve(red, a @ np.asarray(via_volts, dtype=float), q0).q
    q = solve(red, current, start).q
    asm = corot_solver.Assembler(red, corot_solver.element_loads(red, current))
    lu = asm.factor(asm.terms(q)[2])
    if lu is None or not lu.positive_definite():
        raise DeviceError("node_compliance: the settled state's tangent is not positive definite")
    comp = np.array([lu.solve(np.eye(1, red.n_dof, int(k)).ravel())[k] for k in nodes])
    u = float(np.abs(q[nodes] - q0[nodes]).max())
    return {"max_u_mm": u, "compliance_mm_per_mn": comp.tolist(), "force_for_1pct_nn": (0.01 * u / comp * 1e6).tolist()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m validation.fidelity", description=__doc__.split("\n")[0])
    p.add_argument("--chord-eps", type=float, default=float("inf"))
    p.add_argument("--chord-post-ratio", type=float, default=1.0)
    p.add_argument("--piece-mm", type=float, default=corot_solver.PIECE_MM)
    p.add_argument("--no-corot", action="store_true")
    p.add_argument("--corot-linearity", default="",
                   help="comma-separated samples whose linearity the corotational model also measures "
                        "(40 + 20 drives; minutes)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    law = ChordLaw(args.chord_eps, args.chord_post_ratio)
    out: dict[str, Any] = {"chord_eps": law.eps_c, "chord_post_ratio": law.r}
    beam = json.loads((DATA / "fine_reference.json").read_text())["single_beam"]
    currents = [c["current_ma"] for c in beam[0]["cases"]]
    flat, warm = fast_beam(currents, law), fast_beam(sorted(set(WARM_PATH_MA) | set(currents)), law, warm=True)
    out["beam"] = [{"current_ma": i, "fast_flat_mm": flat[i], "fast_warm_mm": warm[i],
                    **{f"fine_ds{e['settings']['ds_mm']}_mm": c["node_dz_mm"]
                       for e in beam for c in e["cases"] if c["current_ma"] == i}} for i in currents]
    mesh = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    vs = [c["volts"] for c in mesh["cases"]]
    out["mesh"] = [{"volts": v, "fine_mm": c["node_dz_mm"], "fast_mm": f.tolist(), "fast_no_gravity_mm": g.tolist()}
                   for v, c, f, g in zip(vs, mesh["cases"], fast_mesh(mesh["sample"], vs, law),
                                         fast_mesh(mesh["sample"], vs, law, gravity=False), strict=True)]
    if not args.no_corot:
        pieces = [args.piece_mm, args.piece_mm / 2]
        beams = {p: fast_beam(currents, piece_mm=p) for p in pieces}
        for row in out["beam"]:
            for p in pieces:
                row[f"corot_{p:g}mm_mm"] = beams[p][row["current_ma"]]
        for row, c in zip(out["mesh"], fast_mesh(mesh["sample"], vs, piece_mm=args.piece_mm), strict=True):
            row[f"corot_{args.piece_mm:g}mm_mm"] = c.tolist()
        static_file = DATA / "fine_static.json"  # the fine rods' static solve (validation.reference_static)
        if static_file.exists():
            static = json.loads(static_file.read_text())
            small = fast_beam(currents, piece_mm=0.175)
            out["beam_static"] = [
                {"current_ma": i, f"corot_{args.piece_mm:g}mm_mm": beams[args.piece_mm][i],
                 "corot_0.175mm_mm": small[i],
                 **{f"fine_static_ds{e['ds_mm']:g}_mm": c["node_dz_mm"]
                    for e in static["single_beam"] for c in e["cases"] if c["current_ma"] == i}} for i in currents]
            cases = [e for e in static.get("mesh", []) if "cases" in e]
            if cases:
                sv = [c["volts"] for c in cases[0]["cases"]]
                corot_cases = fast_mesh(cases[0]["sample"], sv, piece_mm=args.piece_mm)
                out["mesh_static"] = [
                    {"ds_mm": entry["ds_mm"], "volts": v, "fine_static_mm": c["node_dz_mm"],
                     f"corot_{args.piece_mm:g}mm_mm": f.tolist()}
                    for entry in cases for v, c, f in zip(sv, entry["cases"], corot_cases, strict=True)]
            corot_ends: dict[tuple[tuple[float, ...], int], dict[str, NDArray[np.float64]]] = {}
            for entry in static.get("mesh", []):
                for check in entry.get("paths", []):
                    path = (tuple(check["target_volts"]), check["via_index"])
                    if path not in corot_ends:
                        corot_ends[path] = corot_paths(
                            PathSpec(entry["sample"], path[0], check["via_seed"], path[1], 1), args.piece_mm)
                    out.setdefault("load_paths_static_2x2", []).append(
                        {"ds_mm": entry["ds_mm"], "target_volts": check["target_volts"], "via_index": path[1],
                         **{k: {"fine_static_mm": check[k]["node_dz_mm"], "corot_mm": corot_ends[path][k].tolist()}
                            for k in ("via", "via_step", "direct")}})
        out["corot_path_spread_2x2_taut"] = path_spread(mesh["sample"], vs[1], piece_mm=args.piece_mm)
        out["corot_response_curve_2x2"] = response_curve(mesh["sample"], piece_mm=args.piece_mm)
        out["corot_path_spread_2x2_slack"] = path_spread(mesh["sample"], list(SLACK_DRIVE_2X2), piece_mm=args.piece_mm)
        paths_file = DATA / "fine_paths_2x2.json"
        for ref in json.loads(paths_file.read_text())["paths"] if paths_file.exists() else []:
            spec = PathSpec(ref["sample"], tuple(ref["target_volts"]), ref["via_seed"], ref["via_index"],
                            ref["ramp_steps"])
            out.setdefault("load_paths_2x2", []).append(
                {"target_volts": ref["target_volts"], "via_index": ref["via_index"], "ramp_steps": ref["ramp_steps"],
                 **{k: {"fine_mm": ref[f"fine_{k}_dz_mm"], "corot_mm": v.tolist()}
                    for k, v in corot_paths(spec, args.piece_mm).items() if f"fine_{k}_dz_mm" in ref}})
        out["corot_step_ends_2x2_slack"] = corot_step_ends(PathSpec(), piece_mm=args.piece_mm)
        out["first_modes"] = {name: first_modes(name) for name in ("1x8-beams", "4x4", "2x2-nonlinear")}
        out["corot_compliance_2x2_taut"] = node_compliance(mesh["sample"], vs[1])
        out["corot_compliance_2x2_slack"] = node_compliance(mesh["sample"], list(SLACK_DRIVE_2X2))
        four = random_drive(np.random.default_rng(5), build_network(get_sample("4x4")).current_matrix)
        out["corot_path_spread_4x4"] = {"volts": four.tolist(),
                                        **path_spread("4x4", list(four), piece_mm=args.piece_mm)}
    out["linearity"] = {name: linearity(name, law) for name in ("4x4", "2x2-nonlinear")}
    for name in filter(None, args.corot_linearity.split(",")):
        out["linearity"][f"{name} corot"] = linearity(name, n_fit=40, n_test=20, piece_mm=args.piece_mm)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"chord law: eps_c {law.eps_c}, post ratio {law.r}")
    for row in out["beam"]:
        fine = "  ".join(f"{k} {v:.4f}" for k, v in row.items() if k.startswith(("fine", "corot")))
        print(f"1x8 beam {row['current_ma']:6.2f} mA: fast {row['fast_flat_mm']:.4f} "
              f"(warm path {row['fast_warm_mm']:.4f})  {fine}")
    for row in out["mesh"]:
        print(f"2x2 {row['volts']}: fine {np.round(row['fine_mm'], 3)}  fast {np.round(row['fast_mm'], 3)}"
              f"  fast without gravity {np.round(row['fast_no_gravity_mm'], 3)}"
              + "".join(f"  {k} {np.round(v, 3)}" for k, v in row.items() if k.startswith("corot")))
    for key, label in (("corot_path_spread_2x2_taut", f"2x2 at {vs[1]}"),
                       ("corot_path_spread_2x2_slack", f"2x2 at {list(SLACK_DRIVE_2X2)}"),
                       ("corot_path_spread_4x4", "4x4 at a random drive (default_rng(5))")):
        if key in out:
            ps = out[key]
            print(f"corot {label}: node heights reached along 7 load paths spread by {ps['spread_mm']:.4f} mm"
                  f" ({100 * ps['spread_over_max_u']:.1f}% of the largest)")
    for check in out.get("load_paths_2x2", []):
        print(f"2x2 load paths to {check['target_volts']} (validation.reference --what paths; via random drive "
              f"{check['via_index']}, ramp of {check['ramp_steps']}):")
        for k in ("direct", "via_step", "via_ramp"):
            if k in check and (k != "via_ramp" or check["ramp_steps"] > 1):
                fine, corot = np.round(check[k]["fine_mm"], 3), np.round(check[k]["corot_mm"], 3)
                print(f"  {k.replace('_', ' ')}: fine {fine}  corot {corot}")
    for row in out.get("mesh_static", []):
        print(f"2x2 {row['volts']}: static fine rods at ds {row['ds_mm']:g} mm {np.round(row['fine_static_mm'], 3)}"
              + "".join(f"  {k} {np.round(v, 3)}" for k, v in row.items() if k.startswith("corot")))
    for row in out.get("load_paths_static_2x2", []):
        print(f"2x2 load paths to {row['target_volts']} via random drive {row['via_index']}, static fine rods at ds "
              f"{row['ds_mm']:g} mm:")
        for k in ("via", "via_step", "direct"):
            print(f"  {k.replace('_', ' ')}: fine {np.round(row[k]['fine_static_mm'], 3)}  "
                  f"corot {np.round(row[k]['corot_mm'], 3)}")
    for name, f in out.get("first_modes", {}).items():
        print(f"{name} flat, unloaded: first mode of the linear frame mesh {f['linear_ds0.1_hz']:.2f} Hz (ds 0.1 mm), "
              f"{f['linear_ds0.05_hz']:.2f} Hz (ds 0.05 mm); corot {f['corot_hz']:.2f} Hz, superelements "
              f"{f['superelement_hz']:.2f} Hz")
    for end in out.get("corot_step_ends_2x2_slack", []):
        print(f"corot 2x2 damped step response to {list(SLACK_DRIVE_2X2)} ({end['path'].replace('_', ' ')}, zeta "
              f"{end['zeta']}): comes to rest at {np.round(end['end_mm'], 3)} (moved {end['last_10ms_mm']:.1e} mm "
              f"in its last 10 ms)")
    for key, label in (("corot_compliance_2x2_taut", f"2x2 at {vs[1]}"),
                       ("corot_compliance_2x2_slack", f"2x2 at {list(SLACK_DRIVE_2X2)}")):
        if key in out:
            c = out[key]
            print(f"corot {label}: node compliance {np.round(c['compliance_mm_per_mn'], 1)} mm/mN; a vertical force "
                  f"of {np.round(c['force_for_1pct_nn'], 0)} nN moves the node by 1% of the largest displacement "
                  f"({c['max_u_mm']:.2f} mm)")
    for row in out.get("corot_response_curve_2x2", []):
        print(f"corot 2x2, W and N ports at {4 * row['scale']:.1f} V ({row['max_current_ma']:.1f} mA): largest node "
              f"{row['max_u_mm']:.3f} mm, {row['u_per_scale_mm']:.2f} mm per unit scale")
    for name, lin in out["linearity"].items():
        print(f"linearity {name}: max |e| {100 * lin['max_abs_error']:.2f}% L, RMS {100 * lin['rms_error']:.2f}% L"
              f" (largest |u| {100 * lin['max_abs_u_over_l']:.1f}% L; {lin['unsettled_drives']} drives did not settle)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
