"""Scenarios: one TOML file per experiment, parsed here (and only here) into a frozen :class:`Scenario`.

``load_scenario(path, overrides)`` reads the file with tomllib, applies ``--set key=value``
overrides (values read as TOML literals, else strings) and checks every section. Any error is one
line naming the file, the key, the bad value and what is allowed. The layout::

    name = "4x4_magnet_shift"        # default: the file's stem
    description = "..."
    sample = "4x4"                   # a preset of metatwin.core.samples
    seed = 0
    controllers = ["model", "experiment", "hybrid", "broyden"]
    [field]        tesla, angle_deg, model ("uniform" | "magnet"), dx_mm, dy_mm, dtheta_deg
    params = "twin_params.toml"      # a fitted twin (metatwin identify): its keys over these tables
    [perturbation] mass_mg, mass_beam, mass_at, cut = ["row1.2"], stiffness = {"row1.2" = 0.6}
                   (the plant only)
    [target]       shape, amplitude (fraction of L) | file (node displacements, .json/.csv)
    [model]        method ("lsq" | "sweep" | "central"), n_probes, sweep_points, step_v,
                   source ("truth" | "vision"), file
    [measurement]  source ("vision" | "truth"), calibration (path)
    [limits]       min_volts, max_volts, max_current_ma, current_margin
    [experiment]   max_iterations, stop_fraction, fd_step_v
    [broyden]      max_evaluations, stop_fraction, trust_v, min_trust_v, min_step_v
    [camera]       overrides of metatwin.twin.cameras.CameraSpec (passed through, checked by the twin)
    [hil]          keyword options of metatwin.rig.hil.open_hil
    [sim]          overrides of metatwin.twin.mechanics.SimSpec, e.g. model = "corot" (checked here)
    [pi] [au] [serpentine]  the sample's materials and beam shape (metatwin.core.samples), e.g.
                   pi.young_gpa, pi.thickness_um, au.resistivity_ohm_m, serpentine.width_mm: the
                   sample as made, so plant and reference twin both have them (checked here)
    [sequence]     a target in time instead of [target]: fps, duration_s, generator, params, mode, ...
                   (metatwin.control.sequences.config)
    [tracking]     a moving hand's palm as the target instead of [target]: gestures, fps, controller,
                   descent, max_iterations, gain, ... (metatwin.control.tracking.config)
    [optics]       a function instead of a shape: two lasers reflected off the node patches onto a
                   screen, their spots overlapped while a node holds its target (the 3x3-optical
                   sample; metatwin.control.optics.config)
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from metatwin.control.broyden import BroydenConfig
from metatwin.control.config import choice, literal, number, parse_section, set_dotted
from metatwin.control.experiment import ExperimentConfig
from metatwin.control.optics.config import OpticsConfig, parse_optics
from metatwin.control.sequences.config import Sequence, parse_sequence
from metatwin.control.targets import shape_names
from metatwin.control.tracking.config import Tracking, parse_tracking
from metatwin.core.errors import ConfigError
from metatwin.core.overrides import apply_overrides
from metatwin.core.samples import PRESETS, Sample, get_sample
from metatwin.twin.mechanics import SimSpec
from metatwin.twin.statics.stiffness import parse_stiffness

CONTROLLERS = ("model", "experiment", "hybrid", "broyden")


@dataclass(frozen=True)
class TopConfig:
    name: str = ""
    description: str = ""
    sample: str = choice("4x4", tuple(PRESETS))
    seed: int = number(0, 0)
    controllers: tuple[str, ...] = CONTROLLERS
    params: str = ""


@dataclass(frozen=True)
class FieldConfig:
    """The magnet: field (T) and its in-plane angle (deg); the sample's pose in it (mm, deg)."""

    tesla: float = number(0.224, 0.0, 2.0)
    angle_deg: float = number(45.0, -360.0, 360.0)
    model: str = choice("uniform", ("uniform", "magnet"))
    dx_mm: float = number(0.0, -50.0, 50.0)
    dy_mm: float = number(0.0, -50.0, 50.0)
    dtheta_deg: float = number(0.0, -180.0, 180.0)


@dataclass(frozen=True)
class PerturbationConfig:
    """Applied to the plant only: an added mass (mg) on one beam at ``mass_at`` (0..1 of its
    length), and beams cut open (names ``row<r>.<k>`` / ``col<c>.<k>``). ``after_reference``: the
    mass or cut comes after the flat reference frame and the 0 V zero were taken on the intact
    sample, as in the paper, so its sag counts in every measurement (twin and HIL; on the rig the
    reference is what the device shows when the run starts). ``stiffness``: beams of another
    stiffness, ``BEAM:FACTOR`` entries (a TOML table ``{"row1.2" = 0.6}`` or a list
    ``["row1.2:0.6"]``; ``--set perturbation.stiffness=row1.2:0.6``): a damaged segment."""

    mass_mg: float = number(0.0, 0.0, 1000.0)
    mass_beam: str = ""
    mass_at: float = number(0.5, 0.0, 1.0)
    cut: tuple[str, ...] = ()
    after_reference: bool = True
    stiffness: tuple[str, ...] = ()


@dataclass(frozen=True)
class TargetConfig:
    shape: str = choice("dome", shape_names())
    amplitude: float = number(0.1, -0.5, 0.5)
    file: str = ""


@dataclass(frozen=True)
class ModelConfig:
    """How C is obtained: identified on the unperturbed plant (``method``, ``source``) or loaded."""

    method: str = choice("lsq", ("lsq", "sweep", "central"))
    n_probes: int = number(0, 0, 10_000)
    sweep_points: int = number(4, 1, 100)
    step_v: float = number(0.5, 0.001, 2.0)
    source: str = choice("truth", ("truth", "vision"))
    file: str = ""


@dataclass(frozen=True)
class MeasurementConfig:
    source: str = choice("vision", ("vision", "truth"))
    calibration: str = ""


@dataclass(frozen=True)
class LimitsConfig:
    min_volts: float = number(0.0, -10.0, 10.0)
    max_volts: float = number(4.0, -10.0, 10.0)
    max_current_ma: float = number(27.5, 0.001, 100.0)
    current_margin: float = number(0.99, 0.5, 1.0)


@dataclass(frozen=True)
class Scenario:
    """A checked experiment. ``camera``/``hil``/``sim`` are pass-through option tables."""

    path: str
    name: str
    description: str
    sample: str
    seed: int
    controllers: tuple[str, ...]
    field: FieldConfig
    perturbation: PerturbationConfig
    target: TargetConfig
    model: ModelConfig
    measurement: MeasurementConfig
    limits: LimitsConfig
    experiment: ExperimentConfig
    broyden: BroydenConfig
    camera: tuple[tuple[str, Any], ...] = ()
    hil: tuple[tuple[str, Any], ...] = ()
    sim: tuple[tuple[str, Any], ...] = ()
    sequence: Sequence | None = None
    material: tuple[tuple[str, Any], ...] = ()
    tracking: Tracking | None = None
    params: str = ""
    optics: OpticsConfig | None = None

    def sample_spec(self) -> Sample:
        """The scenario's sample: its preset with the ``[pi]``, ``[au]`` and ``[serpentine]`` keys."""
        return apply_overrides(get_sample(self.sample), dict(self.material), source=f"{self.path} [pi/au/serpentine]")

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario (every default filled in), JSON-ready."""
        seq, trk, opt = self.sequence, self.tracking, self.optics
        out = dataclasses.asdict(dataclasses.replace(self, sequence=None, tracking=None, optics=None))
        out["camera"] = dict(self.camera)
        out["hil"] = dict(self.hil)
        out["sim"] = dict(self.sim)
        out["sequence"] = None if seq is None else seq.to_dict()
        out["tracking"] = None if trk is None else trk.to_dict()
        out["optics"] = None if opt is None else opt.to_dict()
        del out["material"]
        for key, value in self.material:
            section, _, leaf = key.partition(".")
            out.setdefault(section, {})[leaf] = value
        return out

    @property
    def perturbed(self) -> bool:
        p = self.perturbation
        f = self.field
        return bool(p.mass_mg > 0 or p.cut or p.stiffness or f.dx_mm or f.dy_mm or f.dtheta_deg)


SECTIONS: dict[str, type] = {
    "field": FieldConfig, "perturbation": PerturbationConfig, "target": TargetConfig,
    "model": ModelConfig, "measurement": MeasurementConfig, "limits": LimitsConfig,
    "experiment": ExperimentConfig, "broyden": BroydenConfig,
}
PASS_THROUGH = ("camera", "hil", "sim")
MATERIAL = ("pi", "au", "serpentine")


def load_scenario(path: str | Path, overrides: dict[str, str] | None = None) -> Scenario:
    """Read, override and check the scenario file ``path``; see the module doc for the layout.

    A ``.json`` file is a run folder's resolved ``scenario.json``: the same run again."""
    src = Path(path)
    try:
        text = src.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{src}: no such scenario file") from None
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read ({exc.strerror})") from None
    if src.suffix == ".json":
        raw = _resolved_tables(text, src)
    else:
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{src}: not valid TOML ({exc})") from None
    source = str(src)
    given = None if overrides is None or "params" not in overrides else str(literal(overrides["params"]))
    if given is not None or (src.suffix != ".json" and isinstance(raw.get("params"), str) and raw["params"]):
        from metatwin.control.identify.paramfile import merge_params

        ppath = Path(given) if given is not None else Path(raw["params"])
        if given is None and not ppath.is_absolute():
            ppath = src.parent / ppath
        merge_params(raw, ppath)  # the fitted twin's keys over the file's own (--set over both)
        raw["params"] = str(ppath)
    if overrides:
        source = f"{src} (with --set)"
        for key, text in overrides.items():
            if key != "params":
                set_dotted(raw, key, literal(text), source)
    return build_scenario(raw, source, src)


def _resolved_tables(text: str, src: Path) -> dict[str, Any]:
    """The tables of a run folder's resolved ``scenario.json`` (:meth:`Scenario.to_dict`)."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{src}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{src}: expected a resolved scenario (a JSON object), got {type(raw).__name__}")
    raw.pop("path", None)
    if isinstance(raw.get("sequence"), dict):
        raw["sequence"].pop("n_frames", None)  # derived from fps and duration_s
    return {k: v for k, v in raw.items() if v is not None}


def build_scenario(raw: dict[str, Any], source: str, path: Path) -> Scenario:
    """Check the parsed tables ``raw`` (see :func:`load_scenario`)."""
    top_keys = {f.name for f in dataclasses.fields(TopConfig)}
    known = top_keys | set(SECTIONS) | set(PASS_THROUGH) | set(MATERIAL) | {"sequence", "tracking", "optics"}
    for key in raw:
        if key not in known:
            raise ConfigError(f"{source}: unknown key '{key}'; allowed keys are: {', '.join(sorted(known))}")
    top = parse_section(TopConfig, {k: v for k, v in raw.items() if k in top_keys}, source, "")
    for c in top.controllers:
        if c not in CONTROLLERS:
            raise ConfigError(f"{source}: key 'controllers' got '{c}'; allowed: {', '.join(CONTROLLERS)}")
    if isinstance(raw.get("perturbation"), dict) and isinstance(raw["perturbation"].get("stiffness"), dict):
        raw["perturbation"]["stiffness"] = stiffness_entries(raw["perturbation"]["stiffness"], source)
    sec: dict[str, Any] = {name: parse_section(cls, raw.get(name, {}), source, name) for name, cls in SECTIONS.items()}
    passthrough = {}
    for name in PASS_THROUGH:
        table = raw.get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: '{name}' must be a table, got {table!r}")
        passthrough[name] = tuple(sorted(table.items()))
    material: list[tuple[str, Any]] = []
    for name in MATERIAL:
        table = raw.get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: '{name}' must be a table, got {table!r}")
        material.extend((f"{name}.{k}", v) for k, v in sorted(table.items()))
    sample = apply_overrides(get_sample(top.sample), dict(material), source=source)
    beams = {b.name for b in sample.beams}
    pert: PerturbationConfig = sec["perturbation"]
    for key, names in (("perturbation.mass_beam", (pert.mass_beam,) if pert.mass_beam else ()),
                       ("perturbation.cut", pert.cut),
                       ("perturbation.stiffness", tuple(n for n, _ in parse_stiffness(pert.stiffness, source)))):
        for n in names:
            if n not in beams:
                raise ConfigError(
                    f"{source}: key '{key}' got '{n}'; allowed: a beam of sample {sample.name} "
                    f"(row0.0..row{sample.n_rows - 1}.{sample.n_cols}, col0.0..col{sample.n_cols - 1}.{sample.n_rows})"
                )
    if pert.mass_mg > 0 and not pert.mass_beam:
        raise ConfigError(f"{source}: key 'perturbation.mass_beam' is empty but mass_mg = {pert.mass_mg}; "
                          "allowed: the name of the loaded beam")
    lim: LimitsConfig = sec["limits"]
    if lim.min_volts >= lim.max_volts:
        raise ConfigError(f"{source}: key 'limits.max_volts' got {lim.max_volts}; allowed: above "
                          f"limits.min_volts = {lim.min_volts}")
    tgt: TargetConfig = sec["target"]
    if tgt.file:
        tgt = dataclasses.replace(tgt, file=str((path.parent / tgt.file) if not Path(tgt.file).is_absolute()
                                               else Path(tgt.file)))
    sim_settings(passthrough["sim"], f"{path} [sim]")  # the model's name and the rest, checked now
    mdl: ModelConfig = sec["model"]
    if mdl.file and not Path(mdl.file).is_absolute():
        mdl = dataclasses.replace(mdl, file=str(path.parent / mdl.file))
    sequence = parse_sequence(raw["sequence"], source, path, sample) if "sequence" in raw else None
    tracking = parse_tracking(raw["tracking"], source, path) if "tracking" in raw else None
    if tracking is not None and sequence is not None:
        raise ConfigError(f"{source}: keys 'sequence' and 'tracking' are both set; allowed: one of them")
    optics = None
    if "optics" in raw:
        if sequence is not None or tracking is not None:
            raise ConfigError(f"{source}: key 'optics' is set with a sequence or tracking; allowed: one of them")
        from metatwin.twin.cameras import camera_for

        stereo = camera_for(sample, {f"camera.{k}": str(v) for k, v in passthrough["camera"]})
        optics = parse_optics(raw["optics"], source, sample, stereo)
    return Scenario(
        str(path), top.name or path.stem, top.description, top.sample, top.seed, top.controllers,
        sec["field"], pert, tgt, mdl, sec["measurement"], lim, sec["experiment"], sec["broyden"],
        passthrough["camera"], passthrough["hil"], passthrough["sim"], sequence, tuple(material), tracking,
        top.params, optics=optics,
    )


def sim_settings(sim: tuple[tuple[str, Any], ...], source: str) -> SimSpec:
    """The twin's :class:`~metatwin.twin.mechanics.SimSpec` from a scenario's ``[sim]`` table;
    an unknown key, model or value is a one-line :class:`ConfigError` naming ``source``."""
    return apply_overrides(SimSpec(), {k: str(v) for k, v in sim}, source=source)


def stiffness_entries(table: dict[str, Any], source: str) -> list[str]:
    """A TOML table ``{"row1.2" = 0.6}`` of ``perturbation.stiffness`` -> ``["row1.2:0.6"]``."""
    out = []
    for beam, factor in table.items():
        if isinstance(factor, bool) or not isinstance(factor, int | float):
            raise ConfigError(f"{source}: key 'perturbation.stiffness.{beam}' got {factor!r}; allowed: a factor in "
                              "(0, 100]")
        out.append(f"{beam}:{float(factor)!r}")
    return out
