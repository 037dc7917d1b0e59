"""The interpolated surface through the node displacements (paper: 21 x 21 = 441 points).

The nodes of an N x M sample sit on a regular grid inside the frame; the ports at the sample's edge
are clamped at z = 0. :func:`interpolate_surface` extends the node grid by the clamped edges
(x = ±L/2 always; y = ±W/2 where the sample has column beams, otherwise the outer rows are
continued flat to the edge) and interpolates through all those points with monotone piecewise
cubics (PCHIP), first along x, then along y, on an n x n grid over the whole sample, L x W.
The surface passes exactly through every node value and, unlike a bicubic spline (which
overshoots a random 4x4 field by ~60%), adds no extrema between the nodes, so the error maps
of the 441 points show the nodes' errors, not the interpolant's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

F64 = NDArray[np.float64]


def surface_knots(sample: Sample, dz_mm: F64) -> tuple[F64, F64, F64]:
    """The interpolation's data: x (a,) and y (b,) knot coordinates (mm, increasing) and z (b, a) mm:
    the node grid with the clamped (or, without column beams, flat-continued) edges added."""
    dz = np.asarray(dz_mm, dtype=float)
    if dz.shape != (sample.n_nodes,):
        raise ConfigError(f"surface: expected {sample.n_nodes} node displacements for sample {sample.name}, "
                          f"got shape {dz.shape}")
    if not np.all(np.isfinite(dz)):
        raise ConfigError("surface: node displacements must be finite (replace invalid nodes first)")
    grid = dz.reshape(sample.n_rows, sample.n_cols)
    xy = sample.node_xy_mm
    xs = xy[: sample.n_cols, 0]
    ys = xy[:: sample.n_cols, 1]
    half_l, half_w = sample.sample.length_mm / 2.0, sample.sample.width_mm / 2.0
    x = np.concatenate([[-half_l], xs, [half_l]])
    z = np.pad(grid, ((0, 0), (1, 1)))  # clamped row ends (W and E ports)
    y = np.concatenate([[-half_w], ys, [half_w]])
    if sample.sample.column_beams:
        z = np.pad(z, ((1, 1), (0, 0)))  # clamped column ends (S and N ports)
    else:
        z = np.pad(z, ((1, 1), (0, 0)), mode="edge")
        z[[0, -1], 0] = 0.0
        z[[0, -1], -1] = 0.0
    return x, y, z


def interpolate_surface(sample: Sample, dz_mm: F64, n: int = 21) -> tuple[F64, F64, F64]:
    """``(X, Y, Z)``, each (n, n) mm: the interpolated surface through the node displacements
    ``dz_mm`` (K,) (node order of :attr:`Sample.node_names`) on an n x n grid spanning the sample
    (``X[j, i]`` = x_i, ``Y[j, i]`` = y_j; 441 points for n = 21)."""
    if n < 2:
        raise ConfigError(f"surface: n must be at least 2, got {n}")
    x, y, z = surface_knots(sample, dz_mm)
    gx = np.linspace(x[0], x[-1], n)
    gy = np.linspace(y[0], y[-1], n)
    along_x = PchipInterpolator(x, z, axis=1)(gx)  # (b, n)
    big_z = PchipInterpolator(y, along_x, axis=0)(gy)  # (n, n)
    big_x, big_y = np.meshgrid(gx, gy)
    return big_x, big_y, np.asarray(big_z, dtype=float)
