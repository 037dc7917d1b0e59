"""Opening what a scenario runs on: the plant (twin, HIL twin or rig), the unperturbed reference
twin the model is identified on, the measure callable and the feasible set.

The perturbation of a scenario goes to the plant only. The reference twin has the same field
strength and model but the sample centred (no dx, dy, dtheta), no added mass and no cut: the
model-driven process must not know about the perturbation. Backends are imported lazily, so a rig
run never loads MuJoCo.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.control.feasible import FeasibleSet, feasible_set
from metatwin.control.measurement import Measure, truth_measure
from metatwin.control.scenario import Scenario, sim_settings
from metatwin.core.backend import Backend, Frame, Limits
from metatwin.core.errors import ConfigError
from metatwin.core.network import build_network
from metatwin.core.samples import Sample, get_sample
from metatwin.twin.mechanics import SimSpec

BACKENDS = ("twin", "hil", "rig")


def limits_of(scn: Scenario) -> Limits:
    lim = scn.limits
    return Limits(lim.min_volts, lim.max_volts, lim.max_current_ma)


def scenario_feasible_set(scn: Scenario) -> FeasibleSet:
    """Bounds and current limit on the intact network and, with cut beams, on the cut one too."""
    sample = scn.sample_spec()
    mats = [build_network(sample).current_matrix]
    if scn.perturbation.cut:
        mats.append(build_network(sample, cut=scn.perturbation.cut).current_matrix)
    return feasible_set(limits_of(scn), mats, scn.limits.current_margin)


def _camera(scn: Scenario, sample: Sample) -> Any:
    from metatwin.twin.cameras import camera_for

    return camera_for(sample, {f"camera.{k}": str(v) for k, v in scn.camera})


def twin_parts(scn: Scenario, *, perturbed: bool) -> tuple[Sample, Any, Any, SimSpec]:
    """The scenario's twin as values: sample (its materials included), field (with the pose when
    ``perturbed``), perturbation (mass, cut, stiffness factors when ``perturbed``) and model
    settings; :func:`open_twin_for` opens it, and a parameter fit moves it."""
    try:
        from metatwin.twin.actuation.field import FieldSpec
        from metatwin.twin.perturb import Perturbation
    except ImportError as exc:
        raise ConfigError(f"backend 'twin' is not available ({exc})") from None
    f = scn.field
    pose = (f.dx_mm, f.dy_mm, f.dtheta_deg) if perturbed else (0.0, 0.0, 0.0)
    field = FieldSpec(tesla=f.tesla, angle_deg=f.angle_deg, model=f.model,
                      dx_mm=pose[0], dy_mm=pose[1], dtheta_deg=pose[2])
    p = scn.perturbation
    pert = Perturbation(mass_mg=p.mass_mg, mass_beam=p.mass_beam, mass_at=p.mass_at, cut=p.cut,
                        stiffness=p.stiffness) if perturbed else Perturbation()
    return scn.sample_spec(), field, pert, _sim(scn)


def open_twin_for(scn: Scenario, *, perturbed: bool) -> Backend:
    """The twin of the scenario's sample (its materials included), with (plant) or without
    (reference) its perturbation."""
    sample, field, pert, sim = twin_parts(scn, perturbed=perturbed)
    try:
        from metatwin.twin.backend import open_twin
    except ImportError as exc:
        raise ConfigError(f"backend 'twin' is not available ({exc})") from None
    return open_twin(sample, field=field, perturbation=pert, camera=_camera(scn, sample), seed=scn.seed, sim=sim)


def _sim(scn: Scenario) -> SimSpec:
    return sim_settings(scn.sim, f"{scn.path} [sim]")


def check_backend(scn: Scenario, backend: str, rig_address: str = "") -> None:
    """Refuse an unknown backend or a rig run without an address or camera source, before anything
    is opened or written."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: unknown '{backend}'; choose one of: {', '.join(BACKENDS)}")
    if backend == "rig":
        if not rig_address:
            raise ConfigError("--backend rig needs --rig HOST:PORT")
        if not dict(scn.hil).get("cameras"):
            raise ConfigError(f"{scn.path}: key 'hil.cameras' is empty; allowed: a camera replay folder "
                              "for --backend rig")
        if scn.measurement.source == "truth":
            raise ConfigError(f"{scn.path}: key 'measurement.source' got 'truth'; allowed: 'vision' "
                              "for --backend rig (a rig frame has no ground truth)")


def open_plant(scn: Scenario, backend: str, rig_address: str = "") -> Backend:
    """The plant the loops drive: ``twin``, ``hil`` (the twin behind the emulated rig) or ``rig``."""
    if backend == "twin":
        return open_twin_for(scn, perturbed=True)
    # the backend's own current check covers the intact and the cut network (rows stacked), since
    # a cut made after the reference leaves the device intact while C is identified
    guard = scenario_feasible_set(scn).current_matrix_ma_per_v
    if backend == "hil":
        try:
            from metatwin.rig.hil import open_hil
        except ImportError as exc:
            raise ConfigError(f"backend 'hil' is not available ({exc})") from None
        twin = open_twin_for(scn, perturbed=True)
        return open_hil(twin, scn.sample, limits=limits_of(scn), current_matrix_ma_per_v=guard,
                        **dict(scn.hil))
    if backend == "rig":
        if not rig_address:
            raise ConfigError("--backend rig needs --rig HOST:PORT")
        try:
            from metatwin.rig.backend import open_rig
        except ImportError as exc:
            raise ConfigError(f"backend 'rig' is not available ({exc})") from None
        opts = dict(scn.hil)
        cameras = opts.pop("cameras", "")
        if not cameras:
            raise ConfigError(f"{scn.path}: key 'hil.cameras' is empty; allowed: a camera replay folder "
                              "for --backend rig")
        return open_rig(rig_address, scn.sample, str(cameras), limits=limits_of(scn),
                        current_matrix_ma_per_v=guard, **opts)
    raise ConfigError(f"--backend: unknown '{backend}'; choose one of: {', '.join(BACKENDS)}")


def calibration_for(scn: Scenario, backend: str, out_dir: Path) -> Path:
    """The stereo calibration file the run uses, copied or written into ``out_dir``.

    A path in ``measurement.calibration`` is used as given; on the twin and HIL, an empty one means
    the ideal calibration of the twin's cameras (from their known geometry).
    """
    dest = out_dir / "calibration.yml"
    try:
        from metatwin.control.vision.calibration import load_calibration, save_calibration
    except ImportError as exc:
        raise ConfigError(f"measurement.source = 'vision' needs metatwin.control.vision ({exc})") from None
    if scn.measurement.calibration:
        cal = load_calibration(scn.measurement.calibration)
    elif backend in ("twin", "hil"):
        from metatwin.control.vision.twin_source import ideal_calibration

        cal = ideal_calibration(_camera(scn, get_sample(scn.sample)))
    else:
        raise ConfigError(f"{scn.path}: key 'measurement.calibration' is empty; allowed: a calibration "
                          "file (metatwin calibrate --backend rig) for --backend rig")
    save_calibration(dest, cal)
    return dest


def make_measure(source: str, scn: Scenario, backend: Backend, calibration: Path | None,
                 flat_from: Backend | None = None) -> Measure:
    """A ``measure(frame)`` for ``backend``: ground truth (``source = "truth"``), or the stereo
    pipeline against a flat reference frame captured after a reset on ``flat_from`` (default
    ``backend``; as the twin's ground truth is relative to the same 0 V state)."""
    if source == "truth":
        return truth_measure
    from metatwin.control.measurement import vision_measure

    if calibration is None:
        raise ConfigError("measurement.source = 'vision' needs a calibration")
    return vision_measure(backend, get_sample(scn.sample), calibration, flat_from=flat_from)


def twin_of(backend: Any) -> Any | None:
    """The twin behind ``backend`` (itself, or inside a TruthOnly or HIL wrapper), or None (a rig)."""
    for _ in range(3):
        if hasattr(backend, "zero_from") and hasattr(backend, "rest_node_z_mm"):
            return backend
        backend = getattr(backend, "inner", None) or getattr(backend, "plant", None)
        if backend is None:
            return None
    return None


def perturb_after_reference(scn: Scenario, plant: Backend, reference: Backend) -> Backend | None:
    """Where the scenario's mass or cut comes after the reference (``perturbation.after_reference``)
    and both ``plant`` and ``reference`` are twins: measure the plant's truth from the intact
    reference's 0 V state, and return the backend to capture the flat reference frame on (the
    intact one); else None (the plant's own 0 V state is the reference: the magnet shift leaves
    the 0 V state as it is, with no current)."""
    p = scn.perturbation
    if not (p.after_reference and (p.mass_mg > 0 or p.cut)) or reference is plant:
        return None
    tp, tr = twin_of(plant), twin_of(reference)
    if tp is None or tr is None:
        return None
    tp.zero_from(tr.rest_node_z_mm())
    return reference


class TruthOnly:
    """A twin backend whose frames carry ground truth and 8 x 8 grey images instead of renders.

    For ground-truth rehearsals where nobody looks at the pictures (benchmarks of the loops, slow
    tests): the twin's settle is ~5-10 ms, its stereo render ~0.1 s. Everything else (limits,
    settling, reset, close) is the wrapped backend's.
    """

    def __init__(self, inner: Any) -> None:
        if not hasattr(inner, "node_dz_mm"):
            raise ConfigError("TruthOnly needs a twin backend (one that knows its true shape)")
        self.inner = inner

    @property
    def n_ports(self) -> int:
        return int(self.inner.n_ports)

    @property
    def limits(self) -> Limits:
        return self.inner.limits

    def apply(self, volts: np.ndarray) -> np.ndarray:
        return np.asarray(self.inner.apply(volts), dtype=float)

    def capture(self) -> Frame:
        grey = np.full((8, 8, 3), 128, dtype=np.uint8)
        t = time.monotonic()
        return Frame(grey, grey, np.asarray(self.inner._volts, dtype=float).copy(), t, t,
                     self.inner.node_xyz_mm(), self.inner.node_dz_mm())

    def reset(self) -> None:
        self.inner.reset()

    def close(self) -> None:
        self.inner.close()

    def __enter__(self) -> TruthOnly:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
