"""The sweep's pictures (PNG, matplotlib's Agg canvas; no pyplot, no global state).

What is drawn depends on the axes; the metric is each controller's max |e| (% of L):

- two listed or evenly spaced axes and nothing drawn: ``max_abs_error_heatmap.png``, one heatmap
  per controller on one colour scale, each cell's value written in it (a failed case: a grey cell);
- one such axis: ``max_abs_error_lines.png``, one line per controller against the swept value;
- anything else (drawn axes, three or more grid axes): ``max_abs_error_scatter.png``, the metric
  against each swept value, and ``max_abs_error_spread.png``, each controller's distribution.

The line, scatter and spread plots carry the paper's bands: the model-driven answer on the
perturbed samples missed by 8–10% of L, the experiment-driven loop ended below 3%.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PAPER_EXPERIMENT_BELOW_PCT", "PAPER_MODEL_BAND_PCT", "write_plots"]

PAPER_MODEL_BAND_PCT = (8.0, 10.0)
PAPER_EXPERIMENT_BELOW_PCT = 3.0
TITLES = {"model": "model-driven", "experiment": "experiment-driven", "hybrid": "hybrid",
          "broyden": "Broyden (Jacobian update)"}
COLORS = {"model": "tab:red", "experiment": "tab:green", "hybrid": "tab:purple", "broyden": "tab:blue"}


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _wrap(title: str, width_in: float) -> str:
    """``title`` in lines that fit a figure ``width_in`` inches wide (about 10 characters an inch)."""
    return textwrap.fill(title, max(30, int(10 * width_in)))


def _label(axis: Any) -> str:
    return axis.label or axis.key


def _tick(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | tuple):
        return ",".join(map(str, v)) or "none"
    return str(v)


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)


def _bands(ax: Any) -> None:
    lo, hi = PAPER_MODEL_BAND_PCT
    ax.axhspan(lo, hi, color="tab:red", alpha=0.12, lw=0, label=f"paper: model-driven {lo:g}–{hi:g}%")
    ax.axhspan(0, PAPER_EXPERIMENT_BELOW_PCT, color="tab:green", alpha=0.10, lw=0,
               label=f"paper: experiment-driven < {PAPER_EXPERIMENT_BELOW_PCT:g}%")


def _values(rows: dict[str, dict[str, Any]], cases: Sequence[Any], controller: str, metric: str) -> np.ndarray:
    out = []
    for c in cases:
        r = rows.get(c.id, {})
        v = r.get(f"metrics.{controller}.{metric}") if r.get("status") == "done" else None
        out.append(np.nan if v is None else 100.0 * float(v))
    return np.asarray(out, dtype=float)


def heatmap(path: Path, title: str, axes: Sequence[Any], cases: Sequence[Any], rows: dict[str, dict[str, Any]],
            controllers: Sequence[str], metric: str = "max_abs_error") -> Path:
    ax_x, ax_y = axes
    nx, ny = len(ax_x.values), len(ax_y.values)
    grids = {}
    for ctl in controllers:
        vals = _values(rows, cases, ctl, metric)
        g = np.full((ny, nx), np.nan)
        for c, v in zip(cases, vals, strict=True):
            g[ax_y.values.index(c.params[ax_y.key]), ax_x.values.index(c.params[ax_x.key])] = v
        grids[ctl] = g
    finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()] + [np.zeros(1)])
    vmax = float(max(finite.max(), 1e-9))
    width = 1.2 + 3.6 * len(controllers)
    fig = _figure(width, 3.9)
    panels = fig.subplots(1, len(controllers), squeeze=False)[0]
    im = None
    for ax, ctl in zip(panels, controllers, strict=True):
        g = grids[ctl]
        ax.set_facecolor("0.8")
        im = ax.imshow(np.ma.masked_invalid(g), origin="lower", cmap="viridis", vmin=0.0, vmax=vmax,
                       aspect="auto", interpolation="nearest")
        for j in range(ny):
            for i in range(nx):
                v = g[j, i]
                text = "failed" if not np.isfinite(v) else f"{v:.1f}"
                shade = "white" if np.isfinite(v) and v < 0.6 * vmax else "black"
                ax.text(i, j, text, ha="center", va="center", fontsize=8, color=shade)
        ax.set_xticks(range(nx), [_tick(v) for v in ax_x.values])
        ax.set_yticks(range(ny), [_tick(v) for v in ax_y.values])
        ax.set_xlabel(_label(ax_x))
        ax.set_ylabel(_label(ax_y))
        ax.set_title(TITLES.get(ctl, ctl))
    if im is not None:
        fig.colorbar(im, ax=list(panels), label="max |e| (% of L)", shrink=0.9)
    fig.suptitle(_wrap(title, width))
    fig.savefig(path)
    return path


def lines(path: Path, title: str, axis: Any, cases: Sequence[Any], rows: dict[str, dict[str, Any]],
          controllers: Sequence[str], metric: str = "max_abs_error") -> Path:
    fig = _figure(7.0, 4.2)
    ax = fig.subplots()
    numeric = _numeric(axis.values)
    xs = [c.params[axis.key] for c in cases]
    pos = np.asarray(xs if numeric else [axis.values.index(x) for x in xs], dtype=float)
    order = np.argsort(pos, kind="stable")
    _bands(ax)
    for ctl in controllers:
        vals = _values(rows, cases, ctl, metric)
        ax.plot(pos[order], vals[order], "o-", color=COLORS.get(ctl), label=TITLES.get(ctl, ctl))
    if not numeric:
        ax.set_xticks(range(len(axis.values)), [_tick(v) for v in axis.values])
    ax.set_xlabel(_label(axis))
    ax.set_ylabel("max |e| (% of L)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(_wrap(title, 7.0), fontsize=10)
    fig.savefig(path)
    return path


def scatter(path: Path, title: str, axes: Sequence[Any], cases: Sequence[Any], rows: dict[str, dict[str, Any]],
            controllers: Sequence[str], metric: str = "max_abs_error") -> Path:
    width = 0.6 + 4.2 * len(axes)
    fig = _figure(width, 3.9)
    panels = fig.subplots(1, len(axes), squeeze=False)[0]
    for ax, axis in zip(panels, axes, strict=True):
        xs = [c.params[axis.key] for c in cases]
        numeric = _numeric(xs)
        known = list(axis.values) or sorted(set(map(str, xs)))
        pos = np.asarray(xs if numeric else [known.index(x) if x in known else known.index(str(x)) for x in xs],
                         dtype=float)
        _bands(ax)
        for ctl in controllers:
            ax.plot(pos, _values(rows, cases, ctl, metric), "o", ms=4, alpha=0.8, color=COLORS.get(ctl),
                    label=TITLES.get(ctl, ctl))
        if not numeric:
            ax.set_xticks(range(len(known)), [_tick(v) for v in known])
        ax.set_xlabel(_label(axis))
        ax.set_ylabel("max |e| (% of L)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    panels[0].legend(fontsize=7)
    fig.suptitle(_wrap(title, width))
    fig.savefig(path)
    return path


def spread(path: Path, title: str, cases: Sequence[Any], rows: dict[str, dict[str, Any]],
           controllers: Sequence[str], metric: str = "max_abs_error") -> Path:
    width = max(6.0, 1.5 + 1.6 * len(controllers))
    fig = _figure(width, 4.2)
    ax = fig.subplots()
    _bands(ax)
    data = [_values(rows, cases, ctl, metric) for ctl in controllers]
    data = [d[np.isfinite(d)] for d in data]
    for i, (ctl, d) in enumerate(zip(controllers, data, strict=True)):
        if d.size == 0:
            continue
        jitter = (np.arange(d.size) % 7 - 3) * 0.03
        ax.plot(i + jitter, d, "o", ms=4, alpha=0.7, color=COLORS.get(ctl))
        q5, q50, q95 = np.percentile(d, [5, 50, 95])
        ax.plot([i - 0.25, i + 0.25], [q50, q50], "k-", lw=2)
        ax.plot([i, i], [q5, q95], "k-", lw=1)
        ax.text(i + 0.3, q50, f"{q50:.2f}\n[{q5:.2f}, {q95:.2f}]", fontsize=7, va="center")
    ax.set_xticks(range(len(controllers)), [TITLES.get(c, c) for c in controllers], fontsize=8)
    ax.set_xlim(-0.6, len(controllers) - 0.1)
    ax.set_ylabel("max |e| (% of L): median, 5–95%")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(_wrap(title, width), fontsize=10)
    fig.savefig(path)
    return path


def write_plots(folder: Path, spec: Any, cases: Sequence[Any], rows: dict[str, dict[str, Any]],
                controllers: Sequence[str]) -> list[Path]:
    """The PNGs for this sweep's axes into ``folder`` (see the module doc); the paths written."""
    if "max_abs_error" not in spec.metrics or not spec.axes or not controllers:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    n_done = sum(1 for c in cases if rows.get(c.id, {}).get("status") == "done")
    title = f"{spec.name}: {spec.description} ({n_done} of {len(cases)} cases)" if spec.description else \
        f"{spec.name}: {n_done} of {len(cases)} cases"
    grid, drawn = spec.grid_axes, spec.drawn_axes
    if not drawn and len(grid) == 2:
        return [heatmap(folder / "max_abs_error_heatmap.png", title, grid, cases, rows, controllers)]
    if not drawn and len(grid) == 1:
        return [lines(folder / "max_abs_error_lines.png", title, grid[0], cases, rows, controllers)]
    return [scatter(folder / "max_abs_error_scatter.png", title, spec.axes, cases, rows, controllers),
            spread(folder / "max_abs_error_spread.png", title, cases, rows, controllers)]
