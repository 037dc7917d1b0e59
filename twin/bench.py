"""``metatwin bench twin``: medians of the twin models' settle times (on the machine that runs it)."""

from __future__ import annotations

import statistics
import sys
import time
from typing import Any

import numpy as np

from metatwin.core.figures import emit_figures
from metatwin.core.network import build_network, random_drive
from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics.solver import TangentCache, build_reduced
from metatwin.twin.statics.solver import solve_static as superelement_solve


def _times(name: str, repeats: int, rng: np.random.Generator, corot: bool = False) -> tuple[
        float, float, dict[str, list[int]]]:
    """Medians of the flat and warm settle times (s) and the Newton iterations of every settle."""
    sample = get_sample(name)
    red: Any
    solve_static: Any
    if not corot:
        red, solve_static = build_reduced(sample, FieldSpec()), superelement_solve
    else:  # its compiled kernels are built (or loaded) before timing
        from metatwin.twin.statics import corot_solver

        red, solve_static = corot_solver.build_corot(sample, FieldSpec()), corot_solver.solve_static
        asm = corot_solver.Assembler(red, corot_solver.element_loads(red, np.zeros(len(sample.beams))))
        asm.terms(np.zeros(red.n_dof))  # (builds the compiled kernels on first use: ~20 s)
        asm.energy(np.zeros(red.n_dof))
        asm.gradient(np.zeros(red.n_dof))
    net = build_network(sample)
    flat, warm = [], []
    iterations: dict[str, list[int]] = {"flat": [], "warm": []}
    for _ in range(repeats):
        cache = TangentCache()  # as a twin backend keeps it between settles
        v = rng.uniform(0.0, 4.0, sample.n_ports)
        i = net.current_matrix @ v
        i *= min(1.0, 27.5 / float(np.abs(i).max()))
        t0 = time.perf_counter()
        res = solve_static(red, i, cache=cache)
        flat.append(time.perf_counter() - t0)
        iterations["flat"].append(res.iterations)
        dv = rng.uniform(-0.1, 0.1, sample.n_ports)  # a small voltage change
        t0 = time.perf_counter()
        iterations["warm"].append(solve_static(red, i + net.current_matrix @ dv, res.q, cache=cache).iterations)
        warm.append(time.perf_counter() - t0)
    return statistics.median(flat), statistics.median(warm), iterations


def _rest_times(name: str, repeats: int, seed: int = 1) -> float:
    """Median time (s) of the corotational settle that ``sim.load_path = "rest"`` makes for every
    command: from the 0 V state to a random drive at the limits (its own random drives, so that
    the other figures' drives stay the ones they were)."""
    from metatwin.twin.statics import corot_solver

    sample = get_sample(name)
    red = corot_solver.build_corot(sample, FieldSpec())
    a = build_network(sample).current_matrix
    q_rest = corot_solver.solve_static(red, np.zeros(len(sample.beams))).q
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(repeats):
        i = a @ random_drive(rng, a)
        t0 = time.perf_counter()
        corot_solver.solve_static(red, i, q_rest)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _jump_times(name: str, repeats: int, seed: int = 2) -> tuple[float, float, int, dict[str, int]]:
    """Large changes on the twin's default model: settles from one random feasible drive to the
    next (each from the last state, as a twin backend makes them; the first from the 0 V state),
    ``repeats`` of them. Median and largest time (s), the settles that found no stable state (the
    failures; each is a bug), and how the states were reached (``settled_by`` counts)."""
    from metatwin.core.errors import DeviceError
    from metatwin.twin.mechanics import SimSpec, get_model

    sample = get_sample(name)
    model = get_model("corot")
    red = model.build(sample, FieldSpec(), SimSpec(), (), ())
    a = build_network(sample).current_matrix
    cache = TangentCache()
    q = model.settle(red, np.zeros(len(sample.beams)), None, tol_mm=1e-7, cache=cache).q
    rng = np.random.default_rng(seed)
    times, failures, how = [], 0, {"path": 0, "snap": 0, "descent": 0, "dynamics": 0}
    for _ in range(repeats):
        i = a @ random_drive(rng, a)
        t0 = time.perf_counter()
        try:
            res = model.settle(red, i, q, tol_mm=1e-7, cache=cache)
        except DeviceError:
            failures += 1
            continue
        times.append(time.perf_counter() - t0)
        q = res.q
        how[res.settled_by] += 1
    return (statistics.median(times) if times else float("nan"), max(times, default=float("nan")), failures,
            how)


def _mixed_kernel_ms(name: str, repeats: int = 30) -> float:
    """Median time (ms) of one evaluation of every piece's mixed terms (``corot.mixed_terms``:
    the compiled kernel, or JAX) at a settled random drive of ``name``."""
    from metatwin.twin.statics import corot, corot_solver

    sample = get_sample(name)
    red = corot_solver.build_corot(sample, FieldSpec())
    i = build_network(sample).current_matrix @ random_drive(np.random.default_rng(0),
                                                            build_network(sample).current_matrix)
    asm = corot_solver.Assembler(red, corot_solver.element_loads(red, i))
    qe = asm.gather(corot_solver.solve_static(red, i).q)
    sig = np.einsum("hij,hj->hi", asm.data["k"], corot.frames(qe, asm.data["chord"])[1])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        corot.mixed_terms(qe, sig, asm.data)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(json_out: bool = False, repeats: int = 15) -> int:
    """Medians of the default (corotational) model's settle times under the plain names
    (``settle_warm_4x4_s``: after a small change, ``settle_flat_4x4_s``: from flat,
    ``settle_jump_4x4_s``: from one random feasible drive to another, ``settle_failures``: the
    jumps that found no stable state, ...), and the superelement model's under
    ``..._superelement`` (4x4: ``repeats`` drives, 8x8: a third)."""
    from metatwin.twin.statics import ckernel
    from metatwin.twin.statics.corot import kernel_kind

    rng = np.random.default_rng(0)
    f4, w4, its = _times("4x4", repeats, rng, corot=True)
    f8, w8, _ = _times("8x8", max(3, repeats // 3), rng, corot=True)
    j4, j4max, fail4, how4 = _jump_times("4x4", repeats)
    j8, _, fail8, _ = _jump_times("8x8", max(1, repeats // 3))
    f4s, w4s, _ = _times("4x4", repeats, rng)
    f8s, w8s, _ = _times("8x8", max(5, repeats // 3), rng)
    out: dict[str, Any] = {
        "model": "corot",
        "kernel": kernel_kind(),
        "kernel_lanes": ckernel.WIDTH if kernel_kind() == "c" else 0,  # pieces a vector statement computes
        "kernel_mixed_4x4_ms": _mixed_kernel_ms("4x4"),
        "settle_warm_4x4_s": w4,
        "settle_flat_4x4_s": f4,
        "settle_warm_8x8_s": w8,
        "settle_flat_8x8_s": f8,
        "ratio_8x8_over_4x4": w8 / w4,
        "ratio_8x8_over_4x4_flat": f8 / f4,
        "settle_rest_4x4_s": _rest_times("4x4", max(3, repeats // 3)),
        "settle_jump_4x4_s": j4,
        "settle_jump_4x4_max_s": j4max,
        "settle_jump_8x8_s": j8,
        "settle_jump_4x4_settled_by": how4,
        "settle_failures": fail4 + fail8,
        "newton_iterations_warm_4x4_min": min(its["warm"]),
        "newton_iterations_warm_4x4_max": max(its["warm"]),
        "newton_iterations_flat_4x4_min": min(its["flat"]),
        "newton_iterations_flat_4x4_max": max(its["flat"]),
        "settle_warm_4x4_superelement_s": w4s,
        "settle_flat_4x4_superelement_s": f4s,
        "settle_warm_8x8_superelement_s": w8s,
        "settle_flat_8x8_superelement_s": f8s,
        "ratio_8x8_over_4x4_superelement": w8s / w4s,
        "corot_over_superelement_warm_4x4": w4 / w4s,
    }
    emit_figures(out, json_out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main("--json" in sys.argv))
