"""The twin backend: port volts -> network currents -> Lorentz loads -> fast static solve ->
MuJoCo rods posed -> two rendered camera images.

``apply`` checks the limits before anything moves, then settles (the fast model's equilibrium,
warm-started from the previous state). ``capture`` poses the MuJoCo flex rods on that equilibrium
and renders the stereo pair; the frame carries the ground truth (node positions and their
out-of-plane displacement from the 0 V state, which is what the cameras measure against the flat
reference frame).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Frame, Limits, check_limits
from metatwin.core.errors import ConfigError
from metatwin.core.network import build_network
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.cameras import CameraSpec, default_camera
from metatwin.twin.mechanics import SimSpec
from metatwin.twin.models.device import build_device
from metatwin.twin.models.optics_scene import add_bench, add_patches, pose_patches
from metatwin.twin.models.scene import add_scene
from metatwin.twin.perturb import Perturbation
from metatwin.twin.pose import RodPoser
from metatwin.twin.statics.solver import TangentCache


@dataclass
class SettleStats:
    """The last settle: Newton ``iterations``, ``wall_s`` (s) and how the state was reached
    (``settled_by``: ``path``, ``snap``, ``descent`` or ``dynamics``, see
    :class:`~metatwin.twin.statics.solver.StaticResult`)."""

    iterations: int = 0
    wall_s: float = 0.0
    settled_by: str = "path"


@dataclass(frozen=True)
class TwinState:
    """A twin at rest: DOF vector ``q`` (mm, rad), the volts (P,) and beam currents (B,, mA) that
    hold it, and the 0 V node heights ``z_zero_mm`` (K,) its truth is measured from (None: its own)."""

    q: NDArray[np.float64]
    volts: NDArray[np.float64]
    current: NDArray[np.float64]
    z_zero_mm: NDArray[np.float64] | None = None


@dataclass
class TwinBackend:
    """The simulated device behind the :class:`metatwin.core.backend.Backend` contract."""

    sample: Sample
    field_spec: FieldSpec = field(default_factory=FieldSpec)
    perturbation: Perturbation = field(default_factory=Perturbation)
    camera: CameraSpec | None = None
    sim: SimSpec = field(default_factory=SimSpec)
    seed: int = 0
    limits_: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        p = self.perturbation
        self.network = build_network(self.sample, cut=p.cut)
        self.mechanics = self.sim.mechanics
        self.reduced: Any = self.mechanics.build(self.sample, self.field_spec, self.sim, p.cut, p.point_masses,
                                                 p.stiffness_factors)
        zero = np.zeros(len(self.sample.beams))
        self._tangent = TangentCache()
        self._q_ref = self.mechanics.settle(self.reduced, zero, None, tol_mm=self.sim.tol_mm, cache=self._tangent).q
        self._q = self._q_ref.copy()
        self._z_zero: NDArray[np.float64] | None = None  # (K,) node heights the truth is measured from
        self._volts = np.zeros(self.sample.n_ports)
        self._current = zero
        self.last = SettleStats()
        self._model: mujoco.MjModel | None = None
        self._renderer: object | None = None
        self._motion: Any = None  # a LinearisedMotion or dynamics_corot.Motion while the twin runs on a clock
        self.optics: Any = None  # a metatwin.twin.optics.TwinOptics once attach_optics is called

    # ----- Backend contract ---------------------------------------------------------------------
    @property
    def n_ports(self) -> int:
        return self.sample.n_ports

    @property
    def limits(self) -> Limits:
        return self.limits_

    def apply(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        v = check_limits(volts, self.limits_, self.network.current_matrix, self.n_ports)
        self._motion = None  # at rest: the static state is what shows
        self.settle(v)
        return v

    def settle(self, volts: NDArray[np.float64], from_flat: bool = False) -> SettleStats:
        """Steady state under ``volts`` (no limit check: use :meth:`apply` for commands), from the
        last state (``sim.load_path = "warm"``), from the 0 V state (``"rest"``) or from flat."""
        t0 = time.perf_counter()
        current = self.network.current_matrix @ np.asarray(volts, dtype=float)
        start = None if from_flat else self._q_ref if self.sim.load_path == "rest" else self._q
        res = self.mechanics.settle(self.reduced, current, start, tol_mm=self.sim.tol_mm, cache=self._tangent)
        self._q, self._volts, self._current = res.q, np.asarray(volts, dtype=float), current
        self.last = SettleStats(res.iterations, time.perf_counter() - t0, res.settled_by)
        return self.last

    def snapshot(self) -> TwinState:
        """The state a command leaves (at rest): enough for another twin of the same scenario to
        go on from here (:meth:`restore`), e.g. a worker process probing around it."""
        return TwinState(self._q.copy(), self._volts.copy(), self._current.copy(),
                         None if self._z_zero is None else self._z_zero.copy())

    def restore(self, state: TwinState) -> None:
        """Go to ``state`` (from :meth:`snapshot` of a twin of the same sample and perturbation)."""
        if state.q.shape != self._q.shape or state.volts.shape != self._volts.shape:
            raise ConfigError(f"restore: a state of {state.q.size} DOFs and {state.volts.size} ports does not fit "
                              f"this twin ({self._q.size} DOFs, {self._volts.size} ports)")
        self._motion = None
        self._q, self._volts, self._current = state.q.copy(), state.volts.copy(), state.current.copy()
        self._z_zero = None if state.z_zero_mm is None else state.z_zero_mm.copy()

    # ----- on a clock ---------------------------------------------------------------------------
    def apply_timed(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Switch the volts now, on the twin's clock: checked as :meth:`apply`; the static
        equilibrium under them is settled (:meth:`static_dz_mm`), and the sample moves towards
        it from where it is, with the velocity it has, as :meth:`advance` lets device time pass:
        by ``sim.motion`` (``linearised``, the default: the dynamics linearised about that
        equilibrium, :class:`~metatwin.twin.dynamics_linearised.LinearisedMotion`, nonlinear until
        the next switch where the settle did not follow the path; ``newmark``:
        the nonlinear corotational Newmark integrator, :class:`~metatwin.twin.dynamics_corot.Motion`).
        Needs the corotational model; :meth:`apply` and :meth:`reset` stop the clock."""
        from metatwin.twin.dynamics_corot import Motion
        from metatwin.twin.dynamics_linearised import LinearisedMotion

        if self.sim.model != "corot":
            raise ConfigError(f"the twin's clocked motion needs sim.model = 'corot', got {self.sim.model!r}")
        v = check_limits(volts, self.limits_, self.network.current_matrix, self.n_ports)
        if self._motion is None:
            self._motion = (LinearisedMotion(self.reduced, self._q, dt_ms=self.sim.linear_dt_ms)
                            if self.sim.motion == "linearised" else Motion(self.reduced, self._q,
                                                                           dt_ms=self.sim.motion_dt_ms))
        self.settle(v)
        if isinstance(self._motion, LinearisedMotion):  # (the settle's tangent: no assembly; after a
            # snap-through or a relaxation the nonlinear integrator takes the frame)
            self._motion.switch(self._current, self._q, self._tangent, nonlinear=self.last.settled_by != "path")
        else:
            self._motion.switch(self._current)
        return v

    def advance(self, dt_ms: float) -> None:
        """Let ``dt_ms`` (ms, >= 0) of device time pass since the last :meth:`apply_timed`."""
        if not dt_ms >= 0:
            raise ConfigError(f"advance: dt_ms must be >= 0, got {dt_ms!r}")
        if self._motion is not None and dt_ms > 0:
            self._motion.advance(dt_ms)

    def static_dz_mm(self) -> NDArray[np.float64]:
        """(K,) node displacements (mm) of the static equilibrium under the last volts (on a
        clock, the state the sample moves towards)."""
        dof = self.reduced.node_dof[:, 2]
        zero = self._q_ref[dof] if self._z_zero is None else self._z_zero
        return np.asarray(self._q[dof] - zero)

    def capture(self) -> Frame:
        from metatwin.twin.render import StereoRenderer

        model, data = self._posed()
        if self._renderer is None:
            self._renderer = StereoRenderer(model, self._camera, np.random.default_rng(self.seed))
        t0 = time.monotonic()
        left, right = self._renderer.render(data)  # type: ignore[attr-defined]
        t1 = time.monotonic()
        return Frame(left, right, self._volts.copy(), t0, t1, self.node_xyz_mm(), self.node_dz_mm())

    def reset(self) -> None:
        self._motion = None
        self._q = self._q_ref.copy()
        self._volts = np.zeros(self.n_ports)
        self._current = np.zeros(len(self.sample.beams))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()  # type: ignore[attr-defined]
            self._renderer = None
        if self.optics is not None:
            self.optics.close()
        self.reset()

    def __enter__(self) -> TwinBackend:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ----- ground truth and models --------------------------------------------------------------
    @property
    def beam_current_ma(self) -> NDArray[np.float64]:
        return self._current.copy()

    def node_xyz_mm(self) -> NDArray[np.float64]:
        """(K, 3) node positions (sample frame, mm) in the current (displayed) state."""
        u = self._displayed[self.reduced.node_dof]
        return np.c_[self.sample.node_xy_mm, np.zeros(self.sample.n_nodes)] + u

    def node_frames(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The nodes' frames in the current (displayed) state: positions (K, 3) (mm, sample frame)
        and rotations from the flat reference (K, 3, 3) (:mod:`metatwin.twin.patches`)."""
        from metatwin.twin.patches import node_rotation_dofs, rotation_matrices

        if not hasattr(self, "_rot_dof"):
            self._rot_dof = node_rotation_dofs(self.reduced)
        return self.node_xyz_mm(), rotation_matrices(self._displayed[self._rot_dof])

    def attach_optics(self, bench: Any, camera: CameraSpec, board: Any | None = None) -> Any:
        """Set up the optical bench around this twin (an :class:`~metatwin.core.optics.OpticalBench`,
        the top camera's intrinsics and sensor, and the :class:`~metatwin.core.board.BoardSpec` laid
        on the screen to calibrate it): the scene is rebuilt with the screen, the spots and the
        camera ``top``; returns the :class:`~metatwin.twin.optics.TwinOptics` (:meth:`capture_screen`,
        its ``trace``)."""
        from metatwin.twin.optics import TwinOptics

        if self.optics is not None:
            self.optics.close()
        if self._renderer is not None:
            self._renderer.close()  # type: ignore[attr-defined]
            self._renderer = None
        self._model = None
        self.optics = TwinOptics(self, bench, camera, self.seed, board)
        return self.optics

    def capture_screen(self) -> Any:
        """The top camera's :class:`~metatwin.core.optics.ScreenFrame` of the screen now (needs
        :meth:`attach_optics`)."""
        if self.optics is None:
            raise ConfigError("capture_screen: this twin has no optical bench (attach_optics)")
        return self.optics.capture()

    def patch_poses(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centres (K, 3) (mm) and rotations (K, 3, 3) of the node patches' gold faces now (a
        sample without patches gives the frames where they would sit)."""
        from metatwin.twin.patches import patch_poses

        return patch_poses(self.sample, *self.node_frames())

    def node_dz_mm(self) -> NDArray[np.float64]:
        """(K,) out-of-plane node displacement from the 0 V state (mm), node order (from the heights
        given to :meth:`zero_from`, if any)."""
        dof = self.reduced.node_dof[:, 2]
        zero = self._q_ref[dof] if self._z_zero is None else self._z_zero
        return np.asarray(self._displayed[dof] - zero)

    def rest_node_z_mm(self) -> NDArray[np.float64]:
        """(K,) node heights (mm, sample frame) of this twin's 0 V state."""
        return np.asarray(self._q_ref[self.reduced.node_dof[:, 2]], dtype=float).copy()

    def zero_from(self, rest_z_mm: NDArray[np.float64]) -> None:
        """Measure the true displacements from these 0 V node heights (K,) (mm) instead of this
        twin's own: another twin's, the intact sample's, when a perturbation came after the
        reference was taken."""
        z = np.asarray(rest_z_mm, dtype=float)
        if z.shape != (self.sample.n_nodes,) or not np.all(np.isfinite(z)):
            raise ConfigError(f"zero_from: expected {self.sample.n_nodes} finite node heights, got shape {z.shape}")
        self._z_zero = z.copy()

    @property
    def _displayed(self) -> NDArray[np.float64]:
        return self._q if self._motion is None else self._motion.q

    @property
    def _camera(self) -> CameraSpec:
        return self.camera or default_camera(self.sample)

    def mujoco_model(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """The rendered scene: device rods + cameras, lights, markers (built once)."""
        if self._model is None:
            spec, layout = build_device(self.sample, self.sim.render_ds_mm, self.perturbation.cut)
            add_scene(spec, self.sample, self._camera, layout.node_bodies)
            self._patch_bodies = add_patches(spec, self.sample) if self.sample.sample.patch_mm > 0 else []
            if self.optics is not None:
                o = self.optics
                o.spot_bodies = add_bench(spec, o.bench, o.camera.fovy_deg, o.camera.image_size,
                                          [laser.color for laser in o.bench.lasers], o.board)
            self._model = spec.compile()
            self._data = mujoco.MjData(self._model)
            self._poser = RodPoser(self._model, layout, self.reduced)
        return self._model, self._data

    def _posed(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model, data = self.mujoco_model()
        self._poser.write(data, self._displayed, self._current)
        if self._patch_bodies:
            pose_patches(model, data, self._patch_bodies, *self.patch_poses())
        mujoco.mj_kinematics(model, data)  # bodies (markers, patches) ...
        mujoco.mj_comPos(model, data)
        mujoco.mj_camlight(model, data)  # ... cameras and lights ...
        mujoco.mj_flex(model, data)  # ... and the rods' rendered vertices
        return model, data


def open_twin(
    sample: Sample,
    *,
    field: FieldSpec | None = None,
    perturbation: Perturbation | None = None,
    camera: CameraSpec | None = None,
    seed: int = 0,
    sim: SimSpec | None = None,
    limits: Limits | None = None,
) -> TwinBackend:
    """A twin of ``sample`` in ``field`` with ``perturbation`` (the plant of a scenario)."""
    return TwinBackend(sample, field or FieldSpec(), perturbation or Perturbation(), camera,
                       sim or SimSpec(), seed, limits or Limits())
