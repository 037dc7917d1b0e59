"""``metatwin bench control``: timings of the closed loop (benchmarks, not timed tests).

Always: the model-driven inverse time (median of ``repeats`` solves, s) for the 4x4 and the 8x8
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


def bench_loops(folder: Path, progress: Any) -> list[dict[str, Any]]:
    """Every scenario of ``folder`` on the twin, ground truth, no renders, one row per controller."""
    from metatwin.control.plants import TruthOnly, open_twin_for
    from metatwin.control.run import run_scenario
    from metatwin.control.scenario import load_scenario

    out = []
    for path in sorted(folder.glob("*.toml")):
        scn = load_scenario(path, {"measurement.source": "truth"})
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
