"""Where a fit's measurements come from: a fresh probe set driven on a backend, or a run folder.

**A fresh probe set** (:func:`probe_volts`, :func:`measure_drives`) reuses the coupling
identification's drives (:mod:`metatwin.control.coupling`): ``lsq``, its random feasible probes
over the whole drive range (combined drives: the large deflections whose stiffening carries
information beyond the linear response), or ``sweep``, its single-port sweeps; or ``walk``, a
random walk of small steps from a random probe (each measured; every settle on the bench and on
the twin is a small change from the last, so it is cheap: ~0.1 s on the 4x4 twin against 1-3 s
for a jump across the range; and a jump across the range can pass the serpentines' bifurcations,
where the stable state reached depends on the finest details of the path, the device's as the
twin's). The held-out drives follow the fitted ones: random probes of their own, or the walk's
last steps (``amplitude`` scales the random probes towards mid-range). The device is reset to 0 V first
and measured against its own 0 V state (the stereo pipeline's flat frame is taken there); each
probe may be measured on several frames and averaged (:func:`averaged`).

**A run folder** (:func:`run_folder_drives`): every evaluation a run measured is in its
recording (``<controller>/drive/volts``, the volts applied, and ``<controller>/shape/measured``,
the node heights, red where a node was invalid), each controller starting from 0 V. A run whose
mass or cut came after the reference measured from the intact sample's 0 V state (``zero =
intact``). Up to ``max_drives`` evaluations are used, spread evenly over the recording in its
order; the last ``heldout`` of them are held out.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.coupling import lsq_probes, sweep_probes
from metatwin.control.evaluate import MeasuredPlant
from metatwin.control.feasible import FeasibleSet
from metatwin.control.identify.data import Drives
from metatwin.control.measurement import Measure, Reading
from metatwin.core.backend import Backend, Frame
from metatwin.core.errors import ConfigError

__all__ = ["PROBE_SETS", "averaged", "measure_drives", "probe_volts", "run_folder_drives"]

F64 = NDArray[np.float64]
PROBE_SETS = ("lsq", "sweep", "walk")
#: the packed RGBA the run log marks an invalid node with (red)
INVALID_RGBA = 0xFF0000FF


def probe_volts(feasible: FeasibleSet, probe_set: str, n_fit: int, n_heldout: int, rng: np.random.Generator,
                walk_step_v: float = 0.2, sweep_points: int = 4, amplitude: float = 1.0) -> tuple[
                    list[F64], list[F64]]:
    """The fitted and the held-out drives (each (P,) volts, projected into ``feasible``). The
    random probes (``lsq``, the walk's start, the held-out ones) are ``amplitude`` of the way from
    mid-range (no current) to the coupling identification's: 1, the whole range."""
    if probe_set not in PROBE_SETS:
        raise ConfigError(f"--probe-set: unknown '{probe_set}'; choose one of: {', '.join(PROBE_SETS)}")
    if n_fit < 1 or n_heldout < 0:
        raise ConfigError(f"--probes must be >= 1 and --heldout >= 0, got {n_fit} and {n_heldout}")
    if not 0.0 < amplitude <= 1.0:
        raise ConfigError(f"--probe-amplitude must be in (0, 1], got {amplitude!r}")

    def random(n: int) -> list[F64]:
        c = feasible.centre_v
        return [feasible.project(c + amplitude * (v - c)) for v in lsq_probes(feasible, rng, n)]

    if probe_set == "lsq":
        drives = random(n_fit)
    elif probe_set == "sweep":
        sweep = sweep_probes(feasible, sweep_points)[1:]  # (the all-lower state is the zero itself)
        pick = np.unique(np.round(np.linspace(0, len(sweep) - 1, min(n_fit, len(sweep)))).astype(int))
        drives = [feasible.project(sweep[i]) for i in pick]
    else:
        if not walk_step_v > 0:
            raise ConfigError(f"--walk-step-v must be > 0, got {walk_step_v!r}")
        drives = random(1)
        for _ in range(n_fit + n_heldout - 1):
            drives.append(feasible.project(drives[-1] + rng.normal(0.0, walk_step_v, feasible.n_ports)))
        return drives[:n_fit], drives[n_fit:]  # (the walk's last steps held out: no jump across the range)
    return drives, random(n_heldout)


def averaged(measure: Measure, backend: Backend, frames: int) -> Measure:
    """``measure`` over ``frames`` frames of the same state (the one given and ``frames - 1``
    captured after it), averaged where every one found the node: the cameras' noise over
    sqrt(frames)."""
    if frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {frames}")
    if frames == 1:
        return measure

    def _measure(frame: Frame) -> Reading:
        reads = [measure(frame)] + [measure(backend.capture()) for _ in range(frames - 1)]
        valid = np.all([np.asarray(r.valid, dtype=bool) for r in reads], axis=0)
        dz = np.mean([np.asarray(r.dz_mm, dtype=float) for r in reads], axis=0)
        return Reading(np.where(valid, dz, np.nan), valid)

    return _measure


def measure_drives(plant: MeasuredPlant, fit_v: list[F64], heldout_v: list[F64], source: str) -> Drives:
    """Measure the drives in order on ``plant`` (from 0 V, after a reset of its backend)."""
    plant.backend.reset()
    evs = [plant.evaluate(v, kind="probe") for v in [*fit_v, *heldout_v]]
    n = len(evs)
    restart = np.zeros(n, dtype=bool)
    restart[0] = True
    heldout = np.r_[np.zeros(len(fit_v), dtype=bool), np.ones(len(heldout_v), dtype=bool)]
    return Drives(np.array([e.applied_v for e in evs]), np.array([e.dz_mm for e in evs]),
                  np.array([e.valid for e in evs]), restart, heldout, "own", source)


def _values(row: Any, field: str) -> Any:
    return row.data.get(field)


def run_folder_drives(folder: str | Path, scenario: Any, max_drives: int = 40, heldout: int = 4) -> Drives:
    """The measured evaluations of the run folder ``folder`` (see the module doc)."""
    from metatwin.control.rrd import read_rrd

    src = Path(folder)
    rrd = src / "run.rrd"
    if not rrd.is_file():
        raise ConfigError(f"--from {src}: no run.rrd (a run folder of metatwin run)")
    summary_path = src / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{summary_path}: not valid JSON ({exc.msg})") from None
        if "sequence" in summary:
            raise ConfigError(f"--from {src}: a sequence run's frames are shapes in motion on the twin's clock; "
                              "identify from a static scenario's run")
    if max_drives < 2 or heldout < 0 or heldout >= max_drives:
        raise ConfigError(f"--max-drives must be >= 2 and above --heldout >= 0, got {max_drives} and {heldout}")
    rows = read_rrd(rrd)
    volts: dict[tuple[str, int], F64] = {}
    heights: dict[tuple[str, int], tuple[F64, NDArray[np.bool_]]] = {}
    for row in rows:
        if row.evaluation is None:
            continue
        parts = row.entity.strip("/").split("/")
        if len(parts) != 3:
            continue
        ctrl, leaf = parts[0], "/".join(parts[1:])
        if leaf == "drive/volts" and _values(row, "BarChart:values"):
            volts[(ctrl, row.evaluation)] = np.asarray(row.data["BarChart:values"][0]["buffer"], dtype=float)
        elif leaf == "shape/measured" and _values(row, "Points3D:positions"):
            pos = np.asarray(row.data["Points3D:positions"], dtype=float)
            colors = np.asarray(row.data.get("Points3D:colors", []), dtype=np.uint64)
            valid = colors != INVALID_RGBA if colors.size == len(pos) else np.ones(len(pos), dtype=bool)
            heights[(ctrl, row.evaluation)] = (pos[:, 2], valid)
    order = [c for c in scenario.controllers if any(k[0] == c for k in volts)]
    keys = [(c, e) for c in order for e in sorted(e for (cc, e) in volts if cc == c) if (c, e) in heights]
    if len(keys) < 2:
        raise ConfigError(f"--from {src}: the recording holds {len(keys)} measured evaluations; need at least 2")
    pick = np.unique(np.round(np.linspace(0, len(keys) - 1, min(max_drives, len(keys)))).astype(int))
    chosen = [keys[i] for i in pick]
    n = len(chosen)
    restart = np.array([i == 0 or chosen[i][0] != chosen[i - 1][0] for i in range(n)])
    held = np.zeros(n, dtype=bool)
    if heldout:
        held[n - min(heldout, n - 1):] = True
    p = scenario.perturbation
    zero = "intact" if p.after_reference and (p.mass_mg > 0 or p.cut) else "own"
    return Drives(np.array([volts[k] for k in chosen]), np.array([heights[k][0] for k in chosen]),
                  np.array([heights[k][1] for k in chosen]), restart, held, zero,
                  f"run folder {src} ({n} of {len(keys)} measured evaluations, controllers {', '.join(order)})")
