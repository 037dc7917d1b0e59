"""The ``[sequence]`` table of a scenario: a target that is a function of time.

Keys: ``fps`` (frames per second of the schedule, and the cameras' rate; default 30, the paper's
cameras), ``duration_s`` (s), ``generator`` (``morph``, ``drip``, ``impact``: :mod:`metatwin.control.sequences`;
or ``file``), ``file`` (a frames file for ``generator = "file"``: JSON ``{"t_s": [...], "frames":
[[mm per node] per frame]}``, by node order, or CSV with a ``t_s`` column and one column per node
name), ``mode`` (``open``: play the planned volts; ``closed``: first correct each frame at rest
from measurements, at most ``evaluations_per_frame`` of them, then play), ``smooth_v_weight``
(the term that keeps the volts from chattering between frames: each frame's plan minimises
``f(V) + smooth_v_weight |V - V_prev|^2``, f in fractions of L squared, the weight per V^2),
``compensate_lag`` (plan each frame's volts for the target at the instant its capture is taken,
one period after its switch, and pre-shape them in time for the device's response, the twin's
modes, so that the moving sample shows the planned shape then: :mod:`.lag`),
``quantise`` (12-bit port volts in the twin, as on the rig), and ``[sequence.params]``: the
generator's own keys (``sequence.params.<key>``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.config import choice, number, parse_section
from metatwin.control.sequences import GENERATORS, generate, generator_params
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample

__all__ = ["Sequence", "SequenceConfig", "parse_sequence"]

#: frames a sequence must have at least
MIN_FRAMES = 2


@dataclass(frozen=True)
class SequenceConfig:
    """See the module doc for the keys."""

    fps: float = number(30.0, 0.5, 240.0, help="frames per second")
    duration_s: float = number(1.0, 0.01, 600.0, help="s")
    generator: str = choice("morph", (*GENERATORS, "file"))
    file: str = ""
    mode: str = choice("open", ("open", "closed"))
    evaluations_per_frame: int = number(6, 2, 100)
    smooth_v_weight: float = number(1e-4, 0.0, 10.0, help="(fraction of L)^2 per V^2")
    compensate_lag: bool = True
    quantise: bool = False

    @property
    def n_frames(self) -> int:
        return round(self.duration_s * self.fps)


@dataclass(frozen=True)
class Sequence:
    """A checked sequence: its settings, the generator's parameters (None for a file) and, for a
    file, its frames."""

    config: SequenceConfig
    params: Any
    file_t_s: tuple[float, ...] = ()
    file_frames_mm: tuple[tuple[float, ...], ...] = ()

    def times_s(self) -> NDArray[np.float64]:
        """(T,) the frames' times (s): ``k / fps``."""
        return np.arange(self.config.n_frames, dtype=float) / self.config.fps

    def targets(self, sample: Sample, times_s: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """(T, K) node targets (mm) at ``times_s`` (default the frames' times); a file's frames
        are interpolated linearly in time and held past their ends."""
        t = self.times_s() if times_s is None else np.asarray(times_s, dtype=float)
        if self.config.generator != "file":
            return generate(self.config.generator, sample, t, self.params)
        ft = np.asarray(self.file_t_s)
        fr = np.asarray(self.file_frames_mm)
        return np.stack([np.interp(t, ft, fr[:, k]) for k in range(fr.shape[1])], axis=1)

    def to_dict(self) -> dict[str, Any]:
        import dataclasses

        out: dict[str, Any] = dataclasses.asdict(self.config)
        out["n_frames"] = self.config.n_frames
        if self.params is not None:
            out["params"] = dataclasses.asdict(self.params)
        return out


def _read_frames(path: Path, sample: Sample, source: str) -> tuple[tuple[float, ...], tuple[tuple[float, ...], ...]]:
    key = "sequence.file"
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{source}: key '{key}': cannot read {path} ({exc.strerror})") from None
    names = list(sample.node_names)
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
            t = [float(x) for x in data["t_s"]]
            frames = [[float(x) for x in row] for row in data["frames"]]
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{source}: key '{key}': {path} must hold 't_s' and 'frames' (numbers): {exc}") from None
    elif path.suffix.lower() == ".csv":
        rows = list(csv.DictReader(text.splitlines()))
        missing = [n for n in ["t_s", *names] if not rows or n not in rows[0]]
        if missing:
            raise ConfigError(f"{source}: key '{key}': {path} lacks the columns {', '.join(missing)}")
        try:
            t = [float(r["t_s"]) for r in rows]
            frames = [[float(r[n]) for n in names] for r in rows]
        except ValueError as exc:
            raise ConfigError(f"{source}: key '{key}': {path} has a value that is not a number ({exc})") from None
    else:
        raise ConfigError(f"{source}: key '{key}' got '{path}'; allowed: a .json or .csv frames file")
    arr = np.asarray(frames, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != sample.n_nodes or len(t) != arr.shape[0] or len(t) < MIN_FRAMES:
        raise ConfigError(f"{source}: key '{key}': {path} has frames of shape {arr.shape} at {len(t)} times; "
                          f"expected at least {MIN_FRAMES} frames of {sample.n_nodes} node values (mm)")
    if not (np.all(np.isfinite(arr)) and np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        raise ConfigError(f"{source}: key '{key}': {path} needs finite values and increasing times")
    return tuple(t), tuple(tuple(r) for r in arr.tolist())


def parse_sequence(table: Any, source: str, path: Path, sample: Sample) -> Sequence:
    """The checked :class:`Sequence` of a scenario's ``[sequence]`` table (``path``: the
    scenario's file, for relative frames files)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: 'sequence' must be a table, got {table!r}")
    params_table = table.get("params", {})
    cfg = parse_section(SequenceConfig, {k: v for k, v in table.items() if k != "params"}, source, "sequence")
    if cfg.n_frames < MIN_FRAMES:
        raise ConfigError(f"{source}: key 'sequence.duration_s' got {cfg.duration_s} at sequence.fps = {cfg.fps}: "
                          f"{cfg.n_frames} frames; allowed: at least {MIN_FRAMES} frames")
    if cfg.generator == "file":
        if not cfg.file:
            raise ConfigError(f"{source}: key 'sequence.file' is empty; allowed: a frames file for generator 'file'")
        if params_table:
            raise ConfigError(f"{source}: key 'sequence.params' is set; allowed: none for generator 'file'")
        fpath = Path(cfg.file) if Path(cfg.file).is_absolute() else path.parent / cfg.file
        t, frames = _read_frames(fpath, sample, source)
        return Sequence(dataclasses.replace(cfg, file=str(fpath)), None, t, frames)
    if cfg.file:
        raise ConfigError(f"{source}: key 'sequence.file' is set with generator '{cfg.generator}'; "
                          "allowed: a file only with generator = \"file\"")
    return Sequence(cfg, generator_params(cfg.generator, params_table, source))
