"""A scripted perturbation rehearsal on the twin: what cutting one beam does to a drive.

The same port volts drive the intact 4x4 sample and one with a beam cut open; the script prints
each node's displacement on both, the difference, and how the cut redistributes the currents.
Run from the repository root::

    python examples/rehearse_cut_beam.py [--cut row1.2] [--volts 2,0,0,0,0,2,...]
"""

from __future__ import annotations

import argparse

import numpy as np

from metatwin.twin import Perturbation, build_network, get_sample, open_twin


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sample", default="4x4")
    parser.add_argument("--cut", default="row1.2", help="the beam to cut, e.g. row1.2 or col0.3")
    parser.add_argument("--volts", default="2,0,1,0,0,2,0,1,1,0,2,0,0,1,0,2", help="port volts, W.. E.. S.. N..")
    args = parser.parse_args()

    sample = get_sample(args.sample)
    volts = np.array([float(v) for v in args.volts.split(",")])
    with open_twin(sample) as intact, open_twin(sample, perturbation=Perturbation(cut=(args.cut,))) as cut:
        intact.apply(volts)  # checked against the limits on each twin's own network, then settled
        cut.apply(volts)
        dz_intact, dz_cut = intact.node_dz_mm(), cut.node_dz_mm()

    names = sample.node_names
    print(f"{args.sample}, {args.cut} cut, volts {volts.tolist()}")
    print(f"{'node':>6} {'intact mm':>10} {'cut mm':>10} {'change mm':>10}")
    for name, a, b in zip(names, dz_intact, dz_cut, strict=True):
        print(f"{name:>6} {a:10.4f} {b:10.4f} {b - a:+10.4f}")
    worst = int(np.argmax(np.abs(dz_cut - dz_intact)))
    print(f"largest change {dz_cut[worst] - dz_intact[worst]:+.4f} mm at {names[worst]} "
          f"({100 * abs(dz_cut[worst] - dz_intact[worst]) / sample.length_mm:.2f}% of L)")

    beams = [b.name for b in sample.beams]
    i_intact = build_network(sample).current_matrix @ volts  # beam mA
    i_cut = build_network(sample, cut=(args.cut,)).current_matrix @ volts
    k = beams.index(args.cut)
    print(f"current in {args.cut}: {i_intact[k]:.3f} mA intact, {i_cut[k]:.3f} mA cut; "
          f"largest current {np.abs(i_intact).max():.2f} -> {np.abs(i_cut).max():.2f} mA")


if __name__ == "__main__":
    main()
