"""``metatwin bench control``: timings of the closed loop (benchmarks, not timed tests).

Always: one measured evaluation of the experiment loop and one iteration's 2P + 1 of them on the
4x4 twin with the stereo pipeline (``eval_cycle_4x4_s``, ``fd_iteration_4x4_s`` with the probes in
worker processes, ``fd_iteration_4x4_sequential_s`` without, their ratio ``fd_iteration_4x4_speedup``:
:func:`evaluation_times`), and the model-driven inverse time (median of ``repeats`` solves, s) for the 4x4 and the 8x8
with a dome target of 0.1 L, on the coupling C identified on the twin exactly as a run does
(``lsq``, 3P probes, ground truth; ``model_inverse_<s>_s``), and on the network-only linear model
below (``model_inverse_<s>_network_s``; no twin needed). The solve time depends on the structure
and conditioning of C and on which limits are active. With ``loops``: every scenario in
``scenarios/`` run on the twin with ground-truth measurement and no rendering
(:class:`metatwin.control.plants.TruthOnly`), reporting evaluations and wall time per controller (minutes).

The network-only model (no twin) is the linear Lorentz-force response of a grounded graph of
nodes: forces proportional to the beam currents of the real resistor network, shared by the end
nodes. It has the shape and sparsity of a real C, which is what an inverse-time benchmark needs.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.control.coupling import LinearModel
from metatwin.control.feasible import feasible_set
from metatwin.control.inverse import solve_inverse
from metatwin.control.targets import shape_target
from metatwin.core.backend import Limits
from metatwin.core.figures import emit_figures
from metatwin.core.network import build_network
from metatwin.core.samples import Sample, get_sample


def network_model(sample: Sample, gain_mm_per_ma: float = 0.1) -> LinearModel:
    """A linear model with the structure of the sample: see the module doc (mm per V)."""
    net = build_network(sample)
    idx = {n: i for i, n in enumerate(sample.node_names)}
    k = sample.n_nodes
    share = np.zeros((k, len(sample.beams)))
    stiff = np.eye(k)
    for b, beam in enumerate(sample.beams):
        ends = [idx[n] for n in (beam.start, beam.end) if n in idx]
        for i in ends:
            share[i, b] += 0.5 if beam.axis == "row" else -0.5
            stiff[i, i] += 1.0
        if len(ends) == 2:
            stiff[ends[0], ends[1]] -= 1.0
            stiff[ends[1], ends[0]] -= 1.0
    c = np.asarray(gain_mm_per_ma * np.linalg.solve(stiff, share @ net.current_matrix), dtype=float)
    return LinearModel(sample.name, c, np.zeros(sample.n_ports), np.zeros(k), "network")


def time_inverse(sample: Sample, model: LinearModel, repeats: int = 50) -> dict[str, float]:
    """Median and best wall time (s) of the model-driven inverse for a 0.1 L dome."""
    fs = feasible_set(Limits(), [build_network(sample).current_matrix])
    target = shape_target(sample, "dome", 0.1)
    solve_inverse(model, target, sample.length_mm, fs)  # warm-up (imports, caches)
    runs = [solve_inverse(model, target, sample.length_mm, fs) for _ in range(max(1, repeats))]
    times = [r.wall_s for r in runs]
    res = runs[-1]
    return {"median_s": statistics.median(times), "min_s": min(times),
            "predicted_max_abs_error": res.max_abs_error, "iterations": float(res.iterations)}


def twin_model(sample: Sample) -> LinearModel:
    """C identified on the unperturbed twin of ``sample`` as a run does (lsq, ground truth)."""
    from metatwin.control.coupling import identify
    from metatwin.control.evaluate import MeasuredPlant
    from metatwin.control.measurement import truth_measure
    from metatwin.control.plants import TruthOnly
    from metatwin.twin.backend import open_twin

    fs = feasible_set(Limits(), [build_network(sample).current_matrix])
    with TruthOnly(open_twin(sample)) as twin:
        plant = MeasuredPlant(twin, truth_measure, fs, np.zeros(sample.n_nodes), sample.length_mm)
        return identify(plant, fs, sample.name, "lsq", rng=np.random.default_rng(0))


def evaluation_times(sample_name: str = "4x4", seed: int = 0, workers: int = 0) -> dict[str, float]:
    """One experiment-loop iteration's measured evaluations on the twin with the stereo pipeline,
    as a run makes them (:class:`~metatwin.control.evaluate.MeasuredPlant`: project, apply and
    settle, render both 1280x720 cameras with the sensor model, detect, triangulate, score): the
    line-search point at a random feasible drive and its 2P central-difference probes (0.05 V).
    ``eval_cycle_s``: the median evaluation, one after the other on the plant (s);
    ``fd_iteration_sequential_s``: the wall time of the 2P + 1 so (s); ``fd_iteration_s``: the
    same iteration as the loop runs it by default, its probes in ``workers`` processes
    (0: :func:`~metatwin.control.probes.default_workers`; :mod:`metatwin.control.probes`), pool
    start-up excluded (a run opens it once). Each after one warm-up iteration."""
    import tempfile

    from metatwin.control.evaluate import MeasuredPlant
    from metatwin.control.experiment import central_pair
    from metatwin.control.measurement import vision_measure
    from metatwin.control.plants import open_twin_for, scenario_feasible_set
    from metatwin.control.probes import ProbePool, default_workers
    from metatwin.control.scenario import build_scenario
    from metatwin.control.vision.calibration import save_calibration
    from metatwin.control.vision.twin_source import ideal_calibration
    from metatwin.core.network import random_drive
    from metatwin.twin.cameras import default_camera

    sample = get_sample(sample_name)
    scn = build_scenario({"sample": sample_name, "seed": seed}, "bench control", Path(f"bench-{sample_name}.toml"))
    a = build_network(sample).current_matrix
    fs = scenario_feasible_set(scn)
    n_workers = workers or default_workers()
    target = shape_target(sample, "dome", 0.1)
    base0 = fs.project(random_drive(np.random.default_rng(seed), a))
    with tempfile.TemporaryDirectory() as tmp, open_twin_for(scn, perturbed=True) as twin:
        cal = Path(tmp) / "calibration.yml"
        save_calibration(cal, ideal_calibration(default_camera(sample)))
        measure = vision_measure(twin, sample, cal)

        def iterations(plant: MeasuredPlant) -> tuple[list[float], list[float]]:
            walls, each, base = [], [], base0
            for _ in range(2):  # (the first is a warm-up: renderer, buffers, the jump to the base drive)
                pairs = [central_pair(base, j, 0.05, 0.0, 4.0) for j in range(sample.n_ports)]
                t0 = time.perf_counter()
                plant.evaluate(base)
                each.append(time.perf_counter() - t0)
                if plant.probes is None:
                    for x in (p for pair in pairs for p in pair):
                        t1 = time.perf_counter()
                        plant.evaluate(x, kind="probe")
                        each.append(time.perf_counter() - t1)
                else:
                    plant.evaluate_many(pairs)
                walls.append(time.perf_counter() - t0)
                base = fs.project(base + np.random.default_rng(seed + 1).uniform(-0.05, 0.05, sample.n_ports))
            return walls, each

        walls, each = iterations(MeasuredPlant(twin, measure, fs, target, sample.length_mm))
        out = {"eval_cycle_s": statistics.median(each[len(each) // 2:]), "fd_iteration_sequential_s": walls[-1],
               "evaluations": float(2 * sample.n_ports + 1), "workers": float(n_workers)}
        if n_workers > 1:
            with ProbePool(scn, n_workers, cal, measure.reference_images) as pool:
                twin.reset()
                walls, _ = iterations(MeasuredPlant(twin, measure, fs, target, sample.length_mm, probes=pool))
        out["fd_iteration_s"] = walls[-1]
    return out


def bench_loops(folder: Path, progress: Any) -> list[dict[str, Any]]:
    """Every scenario of ``folder`` on the twin, ground truth, no renders, one row per controller."""
    from metatwin.control.plants import TruthOnly, open_twin_for
    from metatwin.control.run import run_scenario
    from metatwin.control.scenario import load_scenario

    out = []
    for path in sorted(folder.glob("*.toml")):
        scn = load_scenario(path, {"measurement.source": "truth"})
        if scn.sequence is not None:  # (a sequence has no controllers to compare: bench sequence)
            continue
        if progress is not None:
            print(f"bench: {scn.name} ...", file=progress, flush=True)
        with TruthOnly(open_twin_for(scn, perturbed=True)) as plant, \
                TruthOnly(open_twin_for(scn, perturbed=False)) as reference:
            run = run_scenario(scn, backend="twin", out_dir=Path("runs") / f"bench-{scn.name}", progress=None,
                               plant=plant, reference=reference)
        for row in run.summary["controllers"]:
            out.append({"scenario": scn.name, "controller": row["controller"],
                        "evaluations": row["evaluations"], "wall_s": row["wall_s"],
                        "max_abs_error": row["max_abs_error"]})
    return out


def main(json_out: bool = False, loops: bool = False, scenarios: str = "scenarios") -> int:
    figures: dict[str, Any] = {}
    for name in ("4x4", "8x8"):
        sample = get_sample(name)
        for label, model in (("", twin_model(sample)), ("_network", network_model(sample))):
            t = time_inverse(sample, model)
            figures[f"model_inverse_{name}{label}_s"] = t["median_s"]
            figures[f"model_inverse_{name}{label}_min_s"] = t["min_s"]
            figures[f"model_inverse_{name}{label}_iterations"] = t["iterations"]
            figures[f"model_inverse_{name}{label}_predicted_max_abs_error"] = t["predicted_max_abs_error"]
    ev = evaluation_times("4x4")
    figures["eval_cycle_4x4_s"] = ev["eval_cycle_s"]
    figures["fd_iteration_4x4_s"] = ev["fd_iteration_s"]
    figures["fd_iteration_4x4_sequential_s"] = ev["fd_iteration_sequential_s"]
    figures["fd_iteration_4x4_speedup"] = ev["fd_iteration_sequential_s"] / ev["fd_iteration_s"]
    figures["fd_iteration_4x4_workers"] = int(ev["workers"])
    figures["fd_iteration_4x4_evaluations"] = int(ev["evaluations"])
    if loops:
        t0 = time.perf_counter()
        figures["loops"] = bench_loops(Path(scenarios), sys.stderr)
        figures["loops_wall_s"] = time.perf_counter() - t0
    if json_out or "loops" not in figures:
        emit_figures(figures, json_out)
        return 0
    rows = figures.pop("loops")
    emit_figures(figures, False)
    for row in rows:
        print(f"{row['scenario']:<18} {row['controller']:<11} {row['evaluations']:>5} evaluations "
              f"{row['wall_s']:>8.2f} s  max |e| {100 * row['max_abs_error']:.2f}% L")
    return 0
