"""Finite-difference probes in parallel: worker processes, each with its own twin of the plant.

One SLSQP iteration of the experiment-driven loop measures 2P probes (33 evaluations on the 4x4
with the line-search point), each a small step from the iteration's base point, independent of the
others. :class:`ProbePool` evaluates them in ``workers`` processes: each worker holds a twin of
the run's plant (the same scenario, sample, field and perturbation), its own renderer and the
same measure as the run (the stereo pipeline against the run's own averaged flat frames, or the
ground truth), and evaluates each probe from the base state the parent hands over
(:meth:`~metatwin.twin.backend.TwinBackend.snapshot`). Where the stable state under a probe's
volts is unique, a worker reaches the same state the sequential loop reaches (the sequential loop
settles each probe from the previous one: the same equilibrium within the settle tolerance);
the sensor noise of each worker is its own draw (each worker's renderer is seeded apart), as two
cameras' frames taken at different times would be.

The two probes of one port go to the same worker, one after the other from the base state, so
the difference that makes the gradient sees one renderer's noise statistics. Workers are
started with the ``spawn`` method (a forked MuJoCo/EGL context is not safe) and warm up (build
the twin, compile the scene, render once) when the pool opens, so no iteration pays for it.

Only the twin backend offers this (a HIL or rig plant is one device: its probes are sequential).
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.scenario import Scenario
from metatwin.core.errors import ConfigError

__all__ = ["ProbePool", "ProbeResult", "default_workers", "probe_pool_for"]

#: seeds of the workers' renderers are the scenario's seed plus multiples of this (prime) offset
SEED_STRIDE = 7919


@dataclass(frozen=True)
class ProbeResult:
    """One probe measured in a worker: volts applied (P,), measured ``dz_mm`` (K,) and ``valid``
    (K,), and the twin's truth (``truth_dz_mm`` (K,), ``truth_mm`` (K, 3))."""

    applied_v: NDArray[np.float64]
    dz_mm: NDArray[np.float64]
    valid: NDArray[np.bool_]
    truth_dz_mm: NDArray[np.float64]
    truth_mm: NDArray[np.float64]


def default_workers() -> int:
    """The worker count ``experiment.workers = 0`` means: the machine's cores, at most 4 (a 4x4
    iteration's 16 port pairs split in 4 are ~8 probes a worker; more workers mostly add start-up)."""
    return max(1, min(4, os.cpu_count() or 1))


class ProbePool:
    """``workers`` processes evaluating probes of the scenario ``scn``'s plant twin.

    ``calibration``: the run's stereo calibration file (``measurement.source = "vision"``);
    ``reference_images``: the run's averaged flat (left, right) frames the workers measure against.
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, scn: Scenario, workers: int, calibration: Path | None = None,
                 reference_images: tuple[NDArray[np.uint8], NDArray[np.uint8]] | None = None) -> None:
        if workers < 2:
            raise ConfigError(f"experiment.workers: a probe pool needs at least 2 workers, got {workers}")
        if scn.measurement.source == "vision" and (calibration is None or reference_images is None):
            raise ConfigError("probe pool: the stereo measurement needs the run's calibration and flat frames")
        ctx = mp.get_context("spawn")
        counter = ctx.Value("i", 0)
        self.workers = workers
        self._exec = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init,
                                         initargs=(scn, calibration, reference_images, counter))
        # ``workers`` tasks at once start ``workers`` processes, each building its twin as it starts
        for f in [self._exec.submit(os.getpid) for _ in range(workers)]:
            f.result()

    def evaluate(self, state: Any, groups: Sequence[Sequence[NDArray[np.float64]]]) -> list[list[ProbeResult]]:
        """Each group of volts (P,) measured in one worker, each point from ``state`` (a
        :class:`~metatwin.twin.backend.TwinState`); results in the order given. The groups are
        dealt out in ``workers`` contiguous chunks."""
        n = len(groups)
        bounds = np.linspace(0, n, min(self.workers, n) + 1).round().astype(int) if n else np.array([0])
        chunks = [list(groups[a:b]) for a, b in itertools.pairwise(bounds)]
        futures = [self._exec.submit(_probe_groups, state, chunk) for chunk in chunks]
        out: list[list[ProbeResult]] = []
        for f in futures:
            out.extend(f.result())
        return out

    def close(self) -> None:
        self._exec.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ProbePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----- in the worker process ------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init(scn: Scenario, calibration: Path | None,
          reference_images: tuple[NDArray[np.uint8], NDArray[np.uint8]] | None, counter: Any) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from metatwin.control.measurement import truth_measure, vision_measure
    from metatwin.control.plants import TruthOnly, open_twin_for
    from metatwin.core.samples import get_sample

    with counter.get_lock():
        counter.value += 1
        index = counter.value
    twin = open_twin_for(replace(scn, seed=scn.seed + SEED_STRIDE * index), perturbed=True)
    if scn.measurement.source == "truth":
        backend: Any = TruthOnly(twin)  # a probe's images are never shown: the truth needs no render
        measure: Any = truth_measure
    else:
        backend = twin
        measure = vision_measure(twin, get_sample(scn.sample), str(calibration), reference_images=reference_images)
    backend.capture()  # builds the scene and the renderer
    _WORKER.update(twin=twin, backend=backend, measure=measure)


def _probe_groups(state: Any, groups: list[list[NDArray[np.float64]]]) -> list[list[ProbeResult]]:
    twin, backend, measure = _WORKER["twin"], _WORKER["backend"], _WORKER["measure"]
    out = []
    for group in groups:
        results = []
        for volts in group:
            twin.restore(state)
            applied = np.asarray(backend.apply(volts), dtype=float)
            frame = backend.capture()
            reading = measure(frame)
            results.append(ProbeResult(applied, np.asarray(reading.dz_mm, dtype=float),
                                       np.asarray(reading.valid, dtype=bool),
                                       np.asarray(frame.truth_dz_mm, dtype=float), np.asarray(frame.truth_mm)))
        out.append(results)
    return out


def probe_pool_for(scn: Scenario, backend: str, measure: Any, calibration: Path | None) -> ProbePool | None:
    """The run's probe pool: on the twin backend, where a controller measures finite differences
    (``experiment``, ``hybrid``) and ``experiment.workers`` resolves to 2 or more; else None."""
    workers = scn.experiment.workers or default_workers()
    if backend != "twin" or workers < 2 or not {"experiment", "hybrid"} & set(scn.controllers):
        return None
    if scn.sequence is not None:
        return None
    return ProbePool(scn, workers, calibration, getattr(measure, "reference_images", None))
