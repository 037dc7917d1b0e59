"""Target shapes: implicit surfaces ``z(x, y)`` scaled by the sample size L, or node values from a file.

Every shape is a function of normalised coordinates ``s = 2x/L``, ``t = 2y/W`` (the sample spans
[-1, 1] x [-1, 1]) returning values whose largest magnitude over the square is about 1; the
target is ``u*_i = amplitude * L * z(s_i, t_i)`` at the nodes, ``amplitude`` a fraction of L
(0.1 on the 4x4 gives a 1.8 mm peak). The paper's 4x4 targets have ``f(0) = sum (u*/L)^2`` of
0.05–0.35 (RMS node displacement 1–2.7 mm); :func:`target_summary` reports both.

Shapes: ``dome``, ``bowl`` (inverted dome), ``saddle``, ``tilted_plane``, ``two_peaks``, ``ripple``
(radial cosine), ``wave`` (one period along x), ``ridge`` (a crest along the diagonal), ``valley``
(the negative ridge), and ``peak_valley`` (one up, one down: the paper's Fig. 3b kind of mixed
sign shape). A file target (``.json`` or ``.csv``) gives node displacements in mm, by node name
or as a list in node order.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

Shape = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


def _gauss(s: NDArray[np.float64], t: NDArray[np.float64], s0: float, t0: float,
           w: float) -> NDArray[np.float64]:
    return np.asarray(np.exp(-((s - s0) ** 2 + (t - t0) ** 2) / w**2))


SHAPES: dict[str, Shape] = {
    "dome": lambda s, t: _gauss(s, t, 0.0, 0.0, 0.7),
    "bowl": lambda s, t: -_gauss(s, t, 0.0, 0.0, 0.7),
    "saddle": lambda s, t: s * t,
    "tilted_plane": lambda s, t: 0.5 * (s + t),
    "two_peaks": lambda s, t: _gauss(s, t, -0.45, -0.45, 0.45) + _gauss(s, t, 0.45, 0.45, 0.45),
    "ripple": lambda s, t: np.cos(np.pi * np.hypot(s, t)),
    "wave": lambda s, t: np.sin(np.pi * s),
    "ridge": lambda s, t: np.exp(-((s - t) ** 2) / 0.5),
    "valley": lambda s, t: -np.exp(-((s - t) ** 2) / 0.5),
    "peak_valley": lambda s, t: _gauss(s, t, -0.45, 0.45, 0.45) - _gauss(s, t, 0.45, -0.45, 0.45),
}


def shape_names() -> tuple[str, ...]:
    return tuple(SHAPES)


def normalised_xy(sample: Sample, xy_mm: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(s, t)`` = ``(2x/L, 2y/W)`` for points (n, 2) in mm."""
    return 2.0 * xy_mm[:, 0] / sample.sample.length_mm, 2.0 * xy_mm[:, 1] / sample.sample.width_mm


def shape_target(sample: Sample, shape: str, amplitude: float) -> NDArray[np.float64]:
    """(K,) node targets (mm) of a named shape with peak ``amplitude`` (fraction of L)."""
    if shape not in SHAPES:
        raise ConfigError(f"target.shape: unknown '{shape}'; choose one of: {', '.join(SHAPES)}")
    if not (np.isfinite(amplitude) and abs(amplitude) <= 0.5):
        raise ConfigError(f"target.amplitude must be a fraction of L in [-0.5, 0.5], got {amplitude!r}")
    s, t = normalised_xy(sample, sample.node_xy_mm)
    return np.asarray(amplitude * sample.length_mm * SHAPES[shape](s, t), dtype=float)


def shape_surface(sample: Sample, shape: str, amplitude: float, xy_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """The implicit surface itself at arbitrary points (n, 2) (mm), e.g. for plotting."""
    s, t = normalised_xy(sample, xy_mm)
    return np.asarray(amplitude * sample.length_mm * SHAPES[shape](s, t), dtype=float)


def file_target(sample: Sample, path: str | Path) -> NDArray[np.float64]:
    """(K,) node displacements (mm) from ``path``.

    ``.json``: ``{"dz_mm": [...]}`` (node order), a plain list, or ``{"n0_0": 1.2, ...}`` naming
    every node. ``.csv``: rows ``node,dz_mm`` (a header line is allowed).
    """
    src = Path(path)
    try:
        text = src.read_text()
    except OSError as exc:
        raise ConfigError(f"target.file: cannot read {src} ({exc.strerror})") from None
    if src.suffix == ".json":
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"target.file: {src} is not valid JSON ({exc.msg}, line {exc.lineno})") from None
        if isinstance(raw, dict) and "dz_mm" in raw:
            raw = raw["dz_mm"]
    elif src.suffix == ".csv":
        rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].startswith("#")]
        if rows and rows[0][0].strip().lower() in ("node", "name"):
            rows = rows[1:]
        raw = {r[0].strip(): r[1] for r in rows if len(r) >= 2}
    else:
        raise ConfigError(f"target.file: {src} must end in .json or .csv")
    return _node_values(sample, raw, src)


def _node_values(sample: Sample, raw: object, src: Path) -> NDArray[np.float64]:
    k = sample.n_nodes
    try:
        if isinstance(raw, dict):
            missing = [n for n in sample.node_names if n not in raw]
            extra = [n for n in raw if n not in sample.node_names]
            if missing or extra:
                raise ConfigError(
                    f"target.file: {src} must name exactly the nodes {sample.node_names[0]}.."
                    f"{sample.node_names[-1]}; missing {missing[:3]}, unknown {extra[:3]}"
                )
            vals = np.array([float(raw[n]) for n in sample.node_names])
        else:
            vals = np.asarray(raw, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"target.file: {src} holds a value that is not a number") from None
    if vals.shape != (k,) or not np.all(np.isfinite(vals)):
        raise ConfigError(f"target.file: {src} must give {k} finite displacements (mm), got {vals.size}")
    return vals


def target_summary(target_mm: NDArray[np.float64], length_mm: float) -> dict[str, float]:
    """``f0`` = sum (u*/L)^2, RMS and peak node displacement (mm)."""
    t = np.asarray(target_mm, dtype=float)
    return {"f0": float(np.sum((t / length_mm) ** 2)), "rms_mm": float(np.sqrt(np.mean(t**2))),
            "peak_mm": float(np.max(np.abs(t)))}
