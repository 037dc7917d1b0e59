"""Error report of a shape against its target: per node, and over the interpolated surface.

``e_i = (u_i - u*_i) / L`` at the nodes (fractions of L, NaN where the node was invalid), their
max |e| and RMS; and, as in the paper, the 441-point (21 x 21) interpolated surface of the
measured shape minus that of the target, with its max |e|, RMS and histogram. The surfaces come
from ``metatwin.control.vision.surface.interpolate_surface`` (the one interpolation of the project). An
invalid node is replaced by its target value for the interpolation only (no error is invented
there), and listed in ``invalid``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

HIST_EDGES = np.linspace(-0.10, 0.10, 41)  # fractions of L, 0.5% bins; the ends collect the tails

Grid = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
Interpolator = Callable[[Sample, NDArray[np.float64], int], Grid]


@dataclass(frozen=True)
class ShapeError:
    """Node and surface errors (fractions of L). ``surface_*`` are (n, n) grids, mm and fraction."""

    node_errors: NDArray[np.float64]
    invalid: tuple[str, ...]
    max_abs_error: float
    rms_error: float
    surface_x_mm: NDArray[np.float64]
    surface_y_mm: NDArray[np.float64]
    surface_z_mm: NDArray[np.float64]
    surface_error: NDArray[np.float64]
    surface_max_abs_error: float
    surface_rms_error: float
    hist_counts: NDArray[np.int64]
    hist_edges: NDArray[np.float64]

    def summary(self) -> dict[str, object]:
        """JSON-ready numbers (no grids)."""
        return {
            "max_abs_error": self.max_abs_error, "rms_error": self.rms_error,
            "surface_max_abs_error": self.surface_max_abs_error,
            "surface_rms_error": self.surface_rms_error,
            "node_errors": [None if not np.isfinite(e) else float(e) for e in self.node_errors],
            "invalid_nodes": list(self.invalid),
            "histogram": {"edges": self.hist_edges.tolist(), "counts": self.hist_counts.tolist()},
        }


def interpolate(sample: Sample, dz_mm: NDArray[np.float64], n: int = 21
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``(X, Y, Z)`` (n, n) mm: the surface through the node displacements (vision's interpolation)."""
    try:
        from metatwin.control.vision.surface import interpolate_surface
    except ImportError as exc:
        raise ConfigError(f"error report needs metatwin.control.vision.surface.interpolate_surface ({exc})") from None
    x, y, z = interpolate_surface(sample, np.asarray(dz_mm, dtype=float), n=n)
    return np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(z, dtype=float)


def shape_error(sample: Sample, dz_mm: NDArray[np.float64], valid: NDArray[np.bool_],
                target_mm: NDArray[np.float64], n: int = 21, *,
                interp: Interpolator | None = None) -> ShapeError:
    """The report of shape ``dz_mm`` (K,) (valid mask (K,)) against ``target_mm`` (K,), in mm.

    ``interp(sample, dz_mm, n) -> (X, Y, Z)`` makes the surfaces (default :func:`interpolate`)."""
    surf = interpolate if interp is None else interp
    dz = np.asarray(dz_mm, dtype=float)
    tgt = np.asarray(target_mm, dtype=float)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(dz)
    if dz.shape != (sample.n_nodes,) or tgt.shape != dz.shape or ok.shape != dz.shape:
        raise ConfigError(f"error report: expected ({sample.n_nodes},) shapes, got {dz.shape}, "
                          f"{tgt.shape}, {ok.shape}")
    length = sample.length_mm
    e = np.where(ok, (dz - tgt) / length, np.nan)
    ev = e[ok]
    filled = np.where(ok, dz, tgt)
    x, y, z = surf(sample, filled, n)
    _, _, zt = surf(sample, tgt, n)
    if z.shape != (n, n) or zt.shape != (n, n):
        raise ConfigError(f"error report: the interpolated surface must be {n}x{n}, got {z.shape}")
    se = (z - zt) / length
    counts, edges = np.histogram(np.clip(se.ravel(), HIST_EDGES[0], HIST_EDGES[-1]), bins=HIST_EDGES)
    return ShapeError(
        e, tuple(sample.node_names[i] for i in np.flatnonzero(~ok)),
        float(np.max(np.abs(ev))) if ev.size else float("nan"),
        float(np.sqrt(np.mean(ev**2))) if ev.size else float("nan"),
        x, y, z, se, float(np.max(np.abs(se))), float(np.sqrt(np.mean(se**2))),
        counts.astype(np.int64), edges,
    )


def format_table(rows: list[dict[str, object]]) -> str:
    """The run's table: controller, iterations, evaluations, max |e| and RMS e (% of L), wall time."""
    head = f"{'controller':<12}{'iterations':>11}{'evaluations':>13}{'max |e| %L':>12}{'RMS e %L':>10}{'wall s':>9}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['controller']!s:<12}{r['iterations']!s:>11}{r['evaluations']!s:>13}"
            f"{100 * float(r['max_abs_error']):>12.2f}{100 * float(r['rms_error']):>10.2f}"  # type: ignore[arg-type]
            f"{float(r['wall_s']):>9.2f}"  # type: ignore[arg-type]
        )
    return "\n".join(lines)
