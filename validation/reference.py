"""The fine reference: the serpentine beams as MuJoCo 4 flex rods, settled by time stepping.

This is the physics the fast model (``metatwin.twin.statics``) is checked against, not what the loops use:
every row and column is one discrete elastic rod (box section of the PI ribbon, rest shape = the
serpentine, length kept by edge equality constraints), ports pinned, rows and columns tied at the
crossings; the Lorentz force ``I dl x B(x)`` is recomputed every step from the *current* edge
directions and positions (a follower load), gravity acts on the rod mass.

Settling criterion (documented, stricter than a motion window): the rod approaches equilibrium as
one slow exponential (DESIGN.md §7), so every ``check_steps`` the node heights are recorded and the
limit of the last three records is extrapolated (Aitken's delta-squared, exact for one
exponential). The run stops when the extrapolated limit moves by less than ``tol_mm`` between two
checks and the remaining gap (limit - current) is below ``gap_frac`` of the deflection; the answer
reported is the extrapolated limit, with the gap alongside. A run that hits ``max_steps`` is
reported as not converged, never silently accepted.

``python -m validation.reference --out validation/data/fine_reference.json`` regenerates the reference data
that the fast model is tested against (the single beams take ~30 min, the 2x2 mesh
(``--what mesh``) ~1 h on 2 cores). ``--what paths`` is the load-path check: whether the fine 2x2
ends in one state along a slow ramp, a sudden step and a start from rest (:func:`path_cases`),
and whether the state the reference's own undamped step reaches is an equilibrium
(:func:`zero_step_case`, alone with ``--what zero-step``).

The same rods' static equilibria, without the creep and its extrapolation, and at resolutions a
time-stepped settle cannot reach: ``validation.reference_static`` (Newton on MuJoCo's own forces).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.samples import Sample, get_sample
from metatwin.twin.actuation.field import FieldSpec, field_at
from metatwin.twin.actuation.lorentz import edge_forces_mn, vertex_forces_mn
from metatwin.twin.models.device import RodPiece, device_xml, nodes_on_rods
from metatwin.twin.statics.superelement import GRAVITY_MM_MS2
from validation.fidelity import DATA, SLACK_DRIVE_2X2, PathSpec, beam_currents_for, corot_paths


@dataclass(frozen=True)
class FineSettings:
    """Discretisation and settling settings of the fine reference (mm, ms).

    ``ds_mm`` defaults to the time-stepped reference's resolution, 0.1 mm, where a settle takes
    minutes; it is 8.8-16% stiff at large loads. The fine rods' equilibria are converged at
    ``validation.reference_static.DEFAULT_DS_MM`` (0.025 mm: halving it changes them by <= 1.2%), which the
    static solve reaches by nested refinement (``validation.reference_static.refine``)."""

    ds_mm: float = 0.1
    timestep_ms: float = 0.1
    damping: float = 0.0
    check_steps: int = 200
    tol_mm: float = 2e-4
    gap_frac: float = 0.02
    max_steps: int = 60_000
    gravity: bool = True
    mass_scale: float = 100.0
    follower: bool = True  # False: Lorentz forces from the rest shape (a dead load), for comparison
    #: viscous damping of every rod vertex's translation (mN ms/mm; 0: none, as the stored
    #: references): a damped motion does not overshoot into a neighbouring state
    vertex_damping: float = 0.0


@dataclass(frozen=True)
class FineResult:
    """Settled node heights ``node_z_mm`` (K,) (extrapolated limit), the last simulated heights,
    steps, wall time, whether the criterion was met, and the largest relative stretch of any rod
    edge (the edge constraints are soft: this says how well the rods kept their length)."""

    node_z_mm: NDArray[np.float64]
    simulated_z_mm: NDArray[np.float64]
    steps: int
    wall_s: float
    converged: bool
    max_edge_stretch: float = 0.0


class FineModel:
    """A compiled fine model of ``sample`` with follower Lorentz loads; ``settle(current)``."""

    def __init__(self, sample: Sample, field_spec: FieldSpec, settings: FineSettings = FineSettings(),
                 cut: tuple[str, ...] = (), only_chains: tuple[str, ...] | None = None):
        self.sample, self.field_spec, self.settings = sample, field_spec, settings
        xml, rods = device_xml(sample, ds_mm=settings.ds_mm, cut=cut, timestep_ms=settings.timestep_ms,
                               damping=settings.damping, gravity=False, only_chains=only_chains,
                               mass_scale=settings.mass_scale)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        if settings.vertex_damping:
            self.set_vertex_damping(settings.vertex_damping)
        #: indices (into ``sample.node_names``) of the nodes this model carries, and their bodies
        carried = nodes_on_rods(sample, rods)
        self.nodes: list[int] = [k for k, _, _ in carried]
        self.node_body = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for _, b, _ in carried])
        # per rod: vertex body ids (-1 = pinned: no force needed), vertex address, beam per edge
        self._rods = []
        for rod in rods:
            ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{rod.name}_{j}")
                            for j in range(len(rod.points))])
            free = np.array([b >= 0 and m.body_jntnum[b] == 3 for b in ids])
            flex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, rod.name)
            adr = int(m.flex_vertadr[flex])
            edge_beam = np.where(rod.beam[:-1] == rod.beam[1:], rod.beam[:-1], rod.beam[1:])
            self._rods.append((np.where(free, ids, -1), adr, len(rod.points), edge_beam))
        #: the rods as built (rest points, for dead loads too, and per point its beam and arc fraction)
        self.rods: tuple[RodPiece, ...] = tuple(rods)
        #: per body, the weight of its true mass (mN; the model's mass is scaled up to stiffen the
        #: edge constraints, so gravity is applied from here, not by MuJoCo)
        self.weight_mn = np.zeros((m.nbody, 3))
        if settings.gravity:
            self.weight_mn[:, 2] = -m.body_mass / settings.mass_scale * GRAVITY_MM_MS2

    def vertex_positions(self) -> list[NDArray[np.float64]]:
        return [np.array(self.data.flexvert_xpos[adr:adr + n]) for _, adr, n, _ in self._rods]

    def node_z_mm(self) -> NDArray[np.float64]:
        return np.array(self.data.xpos[self.node_body, 2])

    def set_vertex_damping(self, damping: float) -> None:
        """Viscous damping of every rod vertex's translation from now on (mN ms/mm)."""
        m = self.model
        m.dof_damping[m.jnt_dofadr[m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE]] = damping

    def snapshot(self) -> mujoco.MjData:
        """A copy of the whole simulation state (rod frames and twists included), for :meth:`restore`."""
        copy = mujoco.MjData(self.model)
        mujoco.mj_copyData(copy, self.model, self.data)
        return copy

    def restore(self, snap: mujoco.MjData) -> None:
        mujoco.mj_copyData(self.data, self.model, snap)

    def apply_forces(self, beam_current_ma: NDArray[np.float64]) -> None:
        """The loads of the current state into ``xfrc_applied``: the weight and the Lorentz forces
        on the rods' current edges (``settings.follower``) or on their rest shape."""
        self.data.xfrc_applied[:, :3] = self.weight_mn
        self.data.xfrc_applied[:, 3:] = 0.0
        shapes = self.vertex_positions() if self.settings.follower else [r.points for r in self.rods]
        for (bodies, _, _, edge_beam), pts in zip(self._rods, shapes, strict=True):
            mid = 0.5 * (pts[1:] + pts[:-1])
            f = vertex_forces_mn(edge_forces_mn(pts, beam_current_ma[edge_beam], field_at(self.field_spec, mid)))
            ok = bodies >= 0
            self.data.xfrc_applied[bodies[ok], :3] += f[ok]

    def settle(self, beam_current_ma: NDArray[np.float64], from_rest: bool = False) -> FineResult:
        """Step until settled (see module docstring) under beam currents (mA, ``sample.beams`` order)."""
        s = self.settings
        if from_rest:
            mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        cur = np.asarray(beam_current_ma, dtype=float)
        hist: list[NDArray[np.float64]] = [self.node_z_mm()]
        z0 = hist[0].copy()
        limits: list[NDArray[np.float64]] = []
        t0 = time.perf_counter()
        steps = 0
        converged = False
        limit = hist[0]
        while steps < s.max_steps:
            for _ in range(s.check_steps):
                self.apply_forces(cur)
                mujoco.mj_step(self.model, self.data)
            steps += s.check_steps
            hist.append(self.node_z_mm())
            if len(hist) < 3:
                continue
            a, b, c = hist[-3:]
            d1, d2 = b - a, c - b
            den = d2 - d1
            safe = np.abs(den) > 1e-12
            # Aitken: c - d2^2 / (d2 - d1); where the motion is not one decaying exponential yet
            # (ratio outside (0, 1)), fall back to the current value
            ratio = np.divide(d2, d1, out=np.zeros_like(d2), where=np.abs(d1) > 1e-15)
            use = safe & (ratio > 0) & (ratio < 0.98)
            limit = np.where(use, c - np.divide(d2 * d2, den, out=np.zeros_like(d2), where=safe), c)
            limits.append(limit)
            if len(limits) < 2:
                continue
            scale = max(float(np.abs(limit - z0).max()), 1e-3)
            moved = float(np.abs(limits[-1] - limits[-2]).max())
            gap = float(np.abs(limit - c).max())
            if moved < s.tol_mm and gap < s.gap_frac * scale:
                converged = True
                break
        stretch = float(np.abs(self.data.flexedge_length / self.model.flexedge_length0 - 1.0).max())
        return FineResult(limit, hist[-1], steps, time.perf_counter() - t0, converged, stretch)


def single_beam_cases(ds_mm: float, currents_ma: tuple[float, ...] = (0.05, 0.5, 5.0, 27.5),
                      follower: bool = True, timestep_ms: float = 0.1, mass_scale: float = 100.0) -> dict[str, object]:
    """Fine reference of one beam of the ``1x8-beams`` preset (row 3, no gravity) under several
    currents, each settled from the previous one (a continuation in load)."""
    sample = get_sample("1x8-beams")
    settings = FineSettings(ds_mm=ds_mm, timestep_ms=timestep_ms, gravity=False, max_steps=150_000,
                            follower=follower, mass_scale=mass_scale)
    fine = FineModel(sample, FieldSpec(), settings, only_chains=("row3",))
    k = fine.nodes.index(sample.node_names.index("n3_0"))
    cases = []
    for i in currents_ma:
        r = fine.settle(beam_currents_for(sample, "row3", i))
        cases.append({"current_ma": i, "node_dz_mm": float(r.node_z_mm[k]), "steps": r.steps,
                      "wall_s": round(r.wall_s, 1), "converged": r.converged,
                      "max_edge_stretch": r.max_edge_stretch})
        print(f"ds {ds_mm} mm, {i} mA: {r.node_z_mm[k]:.4f} mm ({r.steps} steps, {r.wall_s:.0f} s, "
              f"edges stretched up to {100 * r.max_edge_stretch:.3f}%)", flush=True)
    return {"sample": "1x8-beams", "chain": "row3", "node": "n3_0", "settings": settings.__dict__,
            "cases": cases}


#: voltage vectors of the 2x2 mesh reference (port order W0 W1 E0 E1 S0 S1 N0 N1): drives that
#: lift every node and so pull every segment taut, where the corotational 2x2 settles within
#: 1-1.5% along different load paths; drives of one row and one column leave the other segments
#: slack, and there its wide legs have several stable states (README, "Where they disagree")
MESH_VOLTS_2X2: tuple[tuple[float, ...], ...] = (
    (1.0, 1.0, 0, 0, 0, 0, 1.0, 1.0),
    (2.0, 2.0, 0, 0, 0, 0, 2.0, 2.0),
    (2.0, 1.0, 0, 0, 0, 0, 2.0, 1.0),
)


def mesh_cases(sample_name: str = "2x2-nonlinear", volts: tuple[tuple[float, ...], ...] = MESH_VOLTS_2X2,
               ds_mm: float = 0.1, timestep_ms: float = 0.1, mass_scale: float = 100.0) -> dict[str, object]:
    """Fine reference of a whole mesh (gravity on) under several port-voltage vectors: node
    displacements relative to the 0 V state."""
    from metatwin.core.network import build_network

    sample = get_sample(sample_name)
    net = build_network(sample)
    settings = FineSettings(ds_mm=ds_mm, timestep_ms=timestep_ms, mass_scale=mass_scale, max_steps=150_000)
    fine = FineModel(sample, FieldSpec(), settings)
    base = fine.settle(np.zeros(len(sample.beams)))
    cases = []
    for v in volts:
        r = fine.settle(net.current_matrix @ np.asarray(v, dtype=float))
        dz = r.node_z_mm - base.node_z_mm
        cases.append({"volts": list(v), "node_dz_mm": dz.tolist(), "steps": r.steps,
                      "wall_s": round(r.wall_s, 1), "converged": r.converged,
                      "max_edge_stretch": r.max_edge_stretch})
        print(f"{sample_name} {v}: {np.round(dz, 4)} ({r.steps} steps, {r.wall_s:.0f} s, "
              f"edges stretched up to {100 * r.max_edge_stretch:.3f}%)", flush=True)
    return {"sample": sample_name, "settings": settings.__dict__, "base_z_mm": base.node_z_mm.tolist(),
            "cases": cases}


#: the load-path check's vertex damping (mN ms/mm): at ds 0.1 mm it settles ~3x faster than the
#: undamped rods and leaves no overshoot to carry them over a barrier on the slow ramp
PATH_VERTEX_DAMPING = 0.004


def path_cases(sample_name: str = "2x2-nonlinear", target_volts: tuple[float, ...] = SLACK_DRIVE_2X2,
               via_seed: int = 0, via_index: int = 2, ramp_steps: int = 8, ds_mm: float = 0.1,
               timestep_ms: float = 0.1, mass_scale: float = 100.0,
               vertex_damping: float = PATH_VERTEX_DAMPING) -> dict[str, object]:
    """Does the fine model end in one state whatever the load path? Node heights (mm, absolute)
    under ``target_volts`` reached along three paths, each settled by the module's criterion:

    - ``via_ramp``: from rest to a random drive (``metatwin.core.network.random_drive``, the
      ``via_index``-th of ``default_rng(via_seed)``), then to the target in ``ramp_steps`` equal
      steps of the currents, each settled: a quasi-static load path, as the corotational model's
      warm settles follow;
    - ``via_step``: from that drive's state to the target in one step (the dynamic overshoot of a
      sudden change can carry the rods over an energy barrier that a slow change does not);
    - ``direct``: from rest to the target in one step;

    and ``via_step_settled_on``: the ``via_step`` state settled once more (does it stay?).

    The corotational model's answers along the same paths are alongside (``corot_*``: node heights
    from its 0 V state, mm); ``fine_*_dz_mm`` are the fine heights from the 0 V state of the mesh
    reference data (``validation/data/fine_reference_2x2.json``) where its settings are these."""
    sample = get_sample(sample_name)
    spec = PathSpec(sample_name, target_volts, via_seed, via_index, ramp_steps)
    via, i_via, i_target, ramp = spec.currents()
    out: dict[str, object] = {"sample": sample_name, "target_volts": list(target_volts), "via_volts": via.tolist(),
                              "via_seed": via_seed, "via_index": via_index, "ramp_steps": ramp_steps,
                              **{f"corot_{k}": v.tolist() for k, v in corot_paths(spec).items()}}

    settings = FineSettings(ds_mm=ds_mm, timestep_ms=timestep_ms, mass_scale=mass_scale, max_steps=150_000,
                            vertex_damping=vertex_damping)
    fine = FineModel(sample, FieldSpec(), settings)
    out["settings"] = settings.__dict__

    def record(key: str, r: FineResult) -> None:
        out[key] = _record(sample_name, key, r)

    record("via", fine.settle(i_via, from_rest=True))
    at_via = fine.snapshot()
    for k, i in enumerate(ramp, 1):
        r = fine.settle(i)
        if k < ramp_steps:
            print(f"  ramp {k}/{ramp_steps}: {np.round(r.node_z_mm, 3)} ({r.steps} steps)", flush=True)
    record("via_ramp", r)
    if ramp_steps == 1:  # a ramp of one step is the step (the settle is deterministic)
        out["via_step"] = out["via_ramp"]
    else:
        fine.restore(at_via)
        record("via_step", fine.settle(i_target))
    # settled on from there: an equilibrium stays where it is, an unfinished settle moves on
    record("via_step_settled_on", fine.settle(i_target))
    record("direct", fine.settle(i_target, from_rest=True))
    ends = np.array([out[k]["node_z_mm"] for k in ("via_ramp", "via_step", "direct")])  # type: ignore[index]
    out["fine_spread_mm"] = float((ends.max(axis=0) - ends.min(axis=0)).max())
    ref = DATA / "fine_reference_2x2.json"
    mesh = json.loads(ref.read_text())["mesh"][0] if ref.exists() else {}
    statics = ("ds_mm", "timestep_ms", "mass_scale", "gravity", "follower")  # (damping changes the path only)
    if mesh.get("sample") == sample_name and all(mesh["settings"].get(n) == settings.__dict__[n] for n in statics):
        for name, z in zip(("via_ramp", "via_step", "direct"), ends, strict=True):
            out[f"fine_{name}_dz_mm"] = (z - np.asarray(mesh["base_z_mm"])).tolist()
    return out


def zero_step_case(sample_name: str = "2x2-nonlinear", target_volts: tuple[float, ...] = SLACK_DRIVE_2X2,
                   ds_mm: float = 0.1, timestep_ms: float = 0.1, mass_scale: float = 100.0,
                   vertex_damping: float = PATH_VERTEX_DAMPING) -> dict[str, object]:
    """The reference's own path (undamped, as ``mesh_cases``): the 0 V state, then ``target_volts``
    in one step; then the same rods with ``vertex_damping`` switched on, settled again: an
    equilibrium stays where it is, an unfinished settle moves on. Then the same two settles with
    the step taken from rest instead (``from_rest``, ``from_rest_then_damped``). Absolute node
    heights (mm)."""
    sample = get_sample(sample_name)
    net_current = PathSpec(sample_name, target_volts).target_currents()
    settings = FineSettings(ds_mm=ds_mm, timestep_ms=timestep_ms, mass_scale=mass_scale, max_steps=150_000)
    fine = FineModel(sample, FieldSpec(), settings)
    out: dict[str, object] = {"sample": sample_name, "target_volts": list(target_volts), "settings": settings.__dict__,
                              "then_vertex_damping": vertex_damping}
    for key, r in (("zero_volts", fine.settle(np.zeros(len(sample.beams)))), ("step", fine.settle(net_current))):
        out[key] = _record(sample_name, key, r)
    fine.set_vertex_damping(vertex_damping)
    out["then_damped"] = _record(sample_name, "then_damped", fine.settle(net_current))
    fine.set_vertex_damping(0.0)  # the same undamped step, but from rest (flat rods, no gravity sag yet)
    out["from_rest"] = _record(sample_name, "from_rest", fine.settle(net_current, from_rest=True))
    fine.set_vertex_damping(vertex_damping)
    out["from_rest_then_damped"] = _record(sample_name, "from_rest_then_damped", fine.settle(net_current))
    return out


def _record(sample_name: str, key: str, r: FineResult) -> dict[str, object]:
    print(f"{sample_name} fine {key}: node heights {np.round(r.node_z_mm, 3)} mm ({r.steps} steps, "
          f"{r.wall_s:.0f} s, {'converged' if r.converged else 'NOT converged'})", flush=True)
    return {"node_z_mm": r.node_z_mm.tolist(), "steps": r.steps, "converged": r.converged, "wall_s": round(r.wall_s, 1)}


def _volts(text: str) -> tuple[float, ...]:
    try:
        volts = tuple(float(v) for v in text.split(","))
    except ValueError:
        volts = (float("nan"),)
    if not all(np.isfinite(volts)):
        raise argparse.ArgumentTypeError(f"expected comma-separated finite port volts, got {text!r}")
    return volts


def _index(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a random drive's index (0, 1, ...), got {text!r}")
    return int(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m validation.reference", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--ds", type=float, nargs="+", default=[0.1, 0.05], help="rod edge lengths (mm)")
    p.add_argument("--what", choices=("beam", "mesh", "all", "paths", "zero-step"), default="beam",
                   help="paths: the 2x2 load-path check (path_cases, then zero_step_case; ~1.5 h); "
                        "zero-step: only its second part (~27 min)")
    p.add_argument("--target", type=_volts, default=SLACK_DRIVE_2X2,
                   help="paths: the drive (comma-separated port volts) the paths end at; another than the default "
                        "skips the zero-step part")
    p.add_argument("--via-index", type=_index, default=2,
                   help="paths: which random drive of default_rng(0) the via paths start from")
    p.add_argument("--ramp-steps", type=int, default=8, help="paths: steps of the quasi-static ramp (1: the step only)")
    p.add_argument("--vertex-damping", type=float, default=PATH_VERTEX_DAMPING,
                   help="paths: viscous damping of the rod vertices (mN ms/mm; the other references have none)")
    p.add_argument("--dt", type=float, default=0.1, help="time step (ms)")
    p.add_argument("--mass-scale", type=float, default=100.0, help="rod mass factor (1: the true mass)")
    p.add_argument("--dead-load", action="store_true", help="beam cases: Lorentz forces from the rest shape")
    args = p.parse_args(argv)
    if len(args.target) != (n := get_sample("2x2-nonlinear").n_ports):
        p.error(f"--target: expected {n} port volts (the 2x2-nonlinear's ports), got {len(args.target)}")
    data: dict[str, object] = {}
    if args.what in ("beam", "all"):
        data["single_beam"] = [single_beam_cases(ds, follower=not args.dead_load, timestep_ms=args.dt,
                                                 mass_scale=args.mass_scale) for ds in args.ds]
    if args.what in ("mesh", "all"):
        data["mesh"] = [mesh_cases(ds_mm=args.ds[0], timestep_ms=args.dt, mass_scale=args.mass_scale)]
    if args.what == "paths":
        data["paths"] = [path_cases(target_volts=args.target, via_index=args.via_index, ramp_steps=args.ramp_steps,
                                    ds_mm=args.ds[0], timestep_ms=args.dt, mass_scale=args.mass_scale,
                                    vertex_damping=args.vertex_damping)]
    if args.what == "zero-step" or (args.what == "paths" and args.target == SLACK_DRIVE_2X2):
        data["zero_step"] = [zero_step_case(ds_mm=args.ds[0], timestep_ms=args.dt, mass_scale=args.mass_scale,
                                            vertex_damping=args.vertex_damping)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(data, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
