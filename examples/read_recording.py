"""Read a run's recording back into numpy: one array per controller and metric, indexed by
evaluation, and the measured node displacements of every evaluation.

    python examples/read_recording.py runs/4x4_magnet_shift [--npz metrics.npz]

(a run folder or its ``run.rrd``). It prints each controller's evaluations and its best and last
max |e|, and with ``--npz`` saves the arrays (``<controller>/<metric>``, ``<controller>/measured_mm``).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from metatwin.control import read_rrd


def arrays(rrd: Path) -> dict[str, np.ndarray]:
    """``{"<controller>/<metric>": (E,) values, "<controller>/measured_mm": (E, K) heights}``, rows
    ordered by evaluation."""
    series: dict[str, list[tuple[int, object]]] = defaultdict(list)
    for row in read_rrd(rrd):
        if row.evaluation is None:
            continue
        controller, _, leaf = row.entity.strip("/").partition("/")
        if leaf.startswith("metrics/") and "Scalars:scalars" in row.data:
            series[f"{controller}/{leaf.removeprefix('metrics/')}"].append(
                (row.evaluation, row.data["Scalars:scalars"][0]))
        elif leaf == "shape/measured" and "Points3D:positions" in row.data:
            series[f"{controller}/measured_mm"].append(
                (row.evaluation, np.asarray(row.data["Points3D:positions"])[:, 2]))
    return {key: np.array([v for _, v in sorted(vals, key=lambda kv: kv[0])]) for key, vals in series.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder (metatwin run --out DIR) or its run.rrd")
    parser.add_argument("--npz", type=Path, default=None, help="also save the arrays to this .npz")
    args = parser.parse_args()
    rrd = args.run / "run.rrd" if args.run.is_dir() else args.run
    data = arrays(rrd)
    for key in sorted(k for k in data if k.endswith("/max_error")):
        controller, err = key.split("/")[0], data[key]
        print(f"{controller:>10}: {err.size:4d} evaluations, max |e| best {100 * err.min():.2f}% "
              f"last {100 * err[-1]:.2f}% of L")
    if args.npz is not None:
        np.savez(args.npz, **data)
        print(f"saved {len(data)} arrays to {args.npz}")


if __name__ == "__main__":
    main()
