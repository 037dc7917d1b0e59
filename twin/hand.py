"""A hand to track (paper Fig. 5a): a MuJoCo scene of a right hand, palm up, with a 4 x 4 grid of
marker discs on the palm, seen by its own stereo pair (``palm_left``, ``palm_right``).

**Frame** (mm): the palm's marker grid centre at the origin, the palm surface in the plane z = 0 at
rest, z towards the cameras, the fingers along +y, the little finger at -x and the thumb at +x.
Marker ``n{r}_{c}`` (row-major, as the sample's nodes) sits at ((c - 1.5) a0, (r - 1.5) a0) at
rest, a0 = ``pitch_mm`` (the paper's 15 mm).

**Bodies and joints.** The palm is four metacarpal strips, one per finger column, each a chain of
four rigid segments (one marker row each: the segments end halfway between marker rows, at
y = -a0, 0, +a0), skin-coloured boxes whose top face is the palm surface:

- ``palm{c}_arch``: a hinge of the whole strip about the palm's long axis (y, through x = 0):
  the transverse arch (a positive arch raises the strips on both sides of the axis: the angle is
  the arch on the -x side, its negative on the +x side);
- ``palm{c}_cmc``: a hinge about x at the wrist (y = ``wrist_y_mm``): the carpometacarpal
  flexion, large for the little and ring fingers' metacarpals, small for the index and middle;
- ``palm{c}_bend1..3``: hinges about x on the top face between the segments: the palm's skin
  folding as the knuckle flexes, so the surface curves instead of tilting as one plate.

Each finger (three capsule phalanges: ``{f}_mcp`` flexion and ``{f}_abd`` abduction at the
knuckle on its strip's end, ``{f}_pip``, ``{f}_dip``) and the thumb (metacarpal on the thenar
side near the wrist: ``thumb_cmc_flex`` towards the cameras, ``thumb_cmc_opp`` across the palm,
``thumb_mcp``, ``thumb_ip``) hang on the palm.

**The palm follows the hand's joints** (:func:`palm_angles`; all angles in degrees): with m_c the
knuckle flexion of column c's finger and s_c its mean with the neighbours' (weight
``neighbour_weight``: the intermetacarpal ligaments and the skin make neighbouring metacarpals
move together),

    palm{c}_cmc   = cmc_gain[c] * s_c
    palm{c}_bend* = bend_gain * s_c                              (each of the three hinges)
    palm{c}_arch  = arch_gain * mean(m) - spread_gain * mean(|abd|)
                    + thumb_arch_gain * (opp + flex / 2)            (index column only)

(``opp`` and ``flex`` the thumb's opposition and carpometacarpal flexion, whose muscles bulge the
thenar side of the palm; ``abd`` the fingers' abduction, which flattens the arch). The markers
are geoms of the segments, so they move with the joints: nothing is painted on.

**Scene.** The sample's lighting and camera models (:mod:`metatwin.twin.models.scene`: the same
directional key light and headlight, the same marker texture, a dark backdrop), the two palm
cameras posed by :func:`metatwin.twin.cameras.camera_pose` about the palm centre, and optionally
a mocap checkerboard (``board``) for calibrating them (:data:`HAND_BOARD`, 7 x 8 squares of 8 mm:
the paper's board scaled to the palm's field of view).

:class:`HandTwin` holds the compiled model, its own ``MjData`` and renderer: ``set_pose`` poses the
hand (hand joints, deg), ``capture()`` renders the pair and carries the markers' ground truth.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.backend import Frame
from metatwin.core.board import BoardSpec
from metatwin.core.errors import ConfigError
from metatwin.twin.cameras import PALM_CAMERA_NAMES, CameraSpec, camera_for_extent, camera_pose
from metatwin.twin.gestures import FINGERS, HAND_JOINTS, REST, Schedule, gesture_pose

# the sample scene's lighting, materials, marker texture and board, shared so that both scenes are
# lit and seen alike
from metatwin.twin.models.scene import (
    _VISUAL_ONLY,
    BOARD_BODY,
    _add_board,
    _add_marker_material,
    _add_materials,
    _add_visual,
    set_board_pose,
)

__all__ = ["HAND_BOARD", "HandSpec", "HandTwin", "build_hand", "default_hand_camera", "palm_angles",
           "palm_joint_names"]

#: the palm rig's calibration board: the paper's 7 x 8 squares, 8 mm each (a 2 mm board would
#: cover ~1% of a view that holds a palm)
HAND_BOARD = BoardSpec(7, 8, 8.0, 8.0)
BACKDROP_Z_MM = -80.0  # below the back of the hand (palm 22 mm thick) and the board poses
_THIN_MM = 0.0005
_PARKED = np.array([0.0, 0.0, -1000.0])
# seen, never touched: no contacts; a density only so that the jointed bodies have a mass (the hand
# is posed kinematically, never simulated)
_SKIN = {**_VISUAL_ONLY, "density": 1.0}
_ROOTS = ("wrist", "thumb_0", "palm0_0", "palm1_0", "palm2_0", "palm3_0")


@dataclass(frozen=True)
class HandSpec:
    """The hand's geometry (mm) and the palm's coupling to the hand's joints (see the module doc).

    ``cmc_gain`` per column from -x (little, ring, middle, index); gains are degrees of palm joint
    per degree of hand joint."""

    pitch_mm: float = 15.0
    wrist_y_mm: float = -50.0
    palm_end_y_mm: float = 38.0
    thickness_mm: float = 22.0
    strip_gap_mm: float = 0.6
    outer_margin_mm: float = 7.0
    cmc_gain: tuple[float, float, float, float] = (0.10, 0.07, 0.05, 0.05)
    bend_gain: float = 0.06
    neighbour_weight: float = 0.35
    arch_gain: float = 0.04
    thumb_arch_gain: float = 0.20
    spread_gain: float = 0.22
    finger_radius_mm: tuple[float, float, float, float] = (6.2, 6.8, 7.2, 7.0)
    finger_mm: tuple[tuple[float, float, float], ...] = ((33.0, 20.0, 18.0), (42.0, 27.0, 20.0),
                                                         (45.0, 28.0, 21.0), (40.0, 24.0, 20.0))
    thumb_mm: tuple[float, float, float] = (45.0, 32.0, 26.0)
    skin_rgba: tuple[float, float, float, float] = (0.80, 0.60, 0.50, 1.0)
    marker_disc_mm: float = field(default=3.0)

    def __post_init__(self) -> None:
        if not self.pitch_mm > 0:
            raise ConfigError(f"hand: pitch_mm must be > 0, got {self.pitch_mm!r}")
        if not self.wrist_y_mm < -2.0 * self.pitch_mm or not self.palm_end_y_mm > 2.0 * self.pitch_mm:
            raise ConfigError("hand: the palm (wrist_y_mm .. palm_end_y_mm) must hold the 4 x 4 marker grid")

    @property
    def pad_mm(self) -> float:
        """Side of a marker's dark pad (mm): 2.3 discs, as the sample's markers."""
        return 2.3 * self.marker_disc_mm

    @property
    def marker_xy_mm(self) -> NDArray[np.float64]:
        """(16, 2) rest positions of the markers (mm), row-major ``n{r}_{c}``."""
        u = (np.arange(4) - 1.5) * self.pitch_mm
        return np.array([(x, y) for y in u for x in u], dtype=float)

    @property
    def extent_mm(self) -> float:
        """The grid's size as a sample's: (4 + 1) pitches."""
        return 5.0 * self.pitch_mm

    def segment_bounds_y_mm(self) -> NDArray[np.float64]:
        """(5,) y of the strip segments' ends (mm): wrist, halfway between marker rows, palm end."""
        a = self.pitch_mm
        return np.array([self.wrist_y_mm, -a, 0.0, a, self.palm_end_y_mm])


def palm_joint_names() -> tuple[str, ...]:
    """The palm's joints, per column: ``palm{c}_arch``, ``palm{c}_cmc``, ``palm{c}_bend1..3``."""
    return tuple(f"palm{c}_{j}" for c in range(4) for j in ("arch", "cmc", "bend1", "bend2", "bend3"))


def palm_angles(hand_deg: NDArray[np.float64], spec: HandSpec) -> NDArray[np.float64]:
    """(20,) palm joint angles (deg, :func:`palm_joint_names` order) from the (J,) hand joints
    (deg, :data:`~metatwin.twin.gestures.HAND_JOINTS` order): the coupling of the module doc."""
    q = np.asarray(hand_deg, dtype=float)
    if q.shape != (len(HAND_JOINTS),):
        raise ConfigError(f"hand: expected {len(HAND_JOINTS)} joint angles, got shape {q.shape}")
    mcp = np.array([q[HAND_JOINTS.index(f"{f}_mcp")] for f in FINGERS])
    abd = np.array([q[HAND_JOINTS.index(f"{f}_abd")] for f in FINGERS])
    thenar = q[HAND_JOINTS.index("thumb_cmc_opp")] + 0.5 * q[HAND_JOINTS.index("thumb_cmc_flex")]
    w = spec.neighbour_weight
    out = []
    for c in range(4):
        nb = [mcp[j] for j in (c - 1, c + 1) if 0 <= j < 4]
        s = (mcp[c] + w * sum(nb)) / (1.0 + w * len(nb))
        arch = spec.arch_gain * float(mcp.mean()) - spec.spread_gain * float(np.abs(abd).mean())
        if FINGERS[c] == "index":
            arch += spec.thumb_arch_gain * thenar
        side = 1.0 if c < 2 else -1.0  # about +y, a strip at -x rises with a positive angle, at +x with a negative
        out += [side * arch, spec.cmc_gain[c] * s, spec.bend_gain * s, spec.bend_gain * s, spec.bend_gain * s]
    return np.asarray(out)


def default_hand_camera(spec: HandSpec | None = None) -> CameraSpec:
    """The palm pair's default: the sample pair's model (15 deg, fovy 30, 1280 x 720, the same
    sensor) placed so the view holds 1.7x the larger of the grid's extent and the board's."""
    hs = spec or HandSpec()
    board = max(HAND_BOARD.squares_x, HAND_BOARD.squares_y) * HAND_BOARD.square_mm + 2 * HAND_BOARD.margin_mm
    return camera_for_extent(max(hs.extent_mm, board))


def build_hand(spec: HandSpec, camera: CameraSpec, board: bool = False) -> mujoco.MjSpec:
    """The hand's scene as an :class:`mujoco.MjSpec` (mm; see the module doc)."""
    ms = mujoco.MjSpec()
    ms.modelname = "hand"
    _add_materials(ms)
    _add_marker_material(ms)
    _add_visual(ms, camera)
    ms.add_material(name="skin", rgba=list(spec.skin_rgba), specular=0.0, shininess=0.0, reflectance=0.0)
    for name, side in zip(PALM_CAMERA_NAMES, ("left", "right"), strict=True):
        pos, rot = camera_pose(camera, side)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        ms.worldbody.add_camera(name=name, pos=pos, quat=quat, fovy=camera.fovy_deg)
    ms.worldbody.add_light(
        name="hand_key", pos=[0.0, 0.0, 3.0 * camera.distance_mm], dir=[0.0, 0.0, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=False,
        diffuse=[0.5, 0.5, 0.5], specular=[0.0, 0.0, 0.0], ambient=[0.1, 0.1, 0.1],
    )
    half = 4.0 * camera.distance_mm
    ms.worldbody.add_geom(name="hand_backdrop", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half, half, half],
                          pos=[0.0, 0.0, BACKDROP_Z_MM], material="scene_backdrop", **_VISUAL_ONLY)
    t = spec.thickness_mm
    wrist = ms.worldbody.add_body(name="wrist", pos=[0.0, spec.wrist_y_mm, -t / 2])
    wrist.add_geom(name="forearm", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[t / 2 + 4.0, 0, 0],
                   fromto=[0.0, -5.0, 0.0, 0.0, -90.0, 0.0], material="skin", **_SKIN)
    _add_palm(ms, spec)
    _add_thumb(ms, spec)
    if board:
        _add_board(ms, HAND_BOARD)
        ms.visual.quality.offsamples = 8  # calibration renders are offline: anti-aliased like real optics
    return ms


def _add_palm(ms: mujoco.MjSpec, spec: HandSpec) -> None:
    a, t = spec.pitch_mm, spec.thickness_mm
    ys = spec.segment_bounds_y_mm()
    rows_y = (np.arange(4) - 1.5) * a
    for c in range(4):
        x = (c - 1.5) * a
        lo, hi = -a / 2 + spec.strip_gap_mm / 2, a / 2 - spec.strip_gap_mm / 2
        if c == 0:
            lo -= spec.outer_margin_mm
        if c == 3:
            hi += spec.outer_margin_mm
        parent = ms.worldbody
        origin = [x, ys[0], 0.0]
        for k in range(4):
            seg = parent.add_body(name=f"palm{c}_{k}", pos=origin)
            if k == 0:
                seg.add_joint(name=f"palm{c}_arch", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 1.0, 0.0],
                              pos=[-x, 0.0, 0.0])
                seg.add_joint(name=f"palm{c}_cmc", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0, 0.0, 0.0])
            else:
                seg.add_joint(name=f"palm{c}_bend{k}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0, 0.0, 0.0])
            length = ys[k + 1] - ys[k]
            seg.add_geom(name=f"palm{c}_{k}_skin", type=mujoco.mjtGeom.mjGEOM_BOX,
                         size=[(hi - lo) / 2, length / 2, t / 2], pos=[(hi + lo) / 2, length / 2, -t / 2],
                         material="skin", **_SKIN)
            seg.add_geom(name=f"marker_n{k}_{c}", type=mujoco.mjtGeom.mjGEOM_BOX,
                         size=[spec.pad_mm / 2, spec.pad_mm / 2, _THIN_MM],
                         pos=[0.0, rows_y[k] - ys[k], 2 * _THIN_MM], material="marker", **_VISUAL_ONLY)
            parent, origin = seg, [0.0, length, 0.0]
        _add_finger(parent, spec, c, [0.0, origin[1], 0.0])


def _add_finger(parent: mujoco.MjsBody, spec: HandSpec, c: int, base: list[float]) -> None:
    name, r = FINGERS[c], spec.finger_radius_mm[c]
    pos = [base[0], base[1] - 0.5 * r, -r]
    for k, (joint, length) in enumerate(zip(("mcp", "pip", "dip"), spec.finger_mm[c], strict=True)):
        body = parent.add_body(name=f"{name}_{k}", pos=pos)
        if k == 0:
            body.add_joint(name=f"{name}_abd", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 0.0, -1.0])
        body.add_joint(name=f"{name}_{joint}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0, 0.0, 0.0])
        rad = r * (1.0 - 0.08 * k)
        body.add_geom(name=f"{name}_{k}_skin", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[rad, 0, 0],
                      fromto=[0.0, 0.0, 0.0, 0.0, length, 0.0], material="skin", **_SKIN)
        parent, pos = body, [0.0, length, 0.0]


def _add_thumb(ms: mujoco.MjSpec, spec: HandSpec) -> None:
    a = spec.pitch_mm
    x0 = 2.0 * a + spec.outer_margin_mm - 2.0  # under the thenar side of the index strip's margin
    ang = math.radians(-35.0)  # the thumb points 35 deg from +y towards +x
    quat = [math.cos(ang / 2), 0.0, 0.0, math.sin(ang / 2)]
    r = 9.0
    parent = ms.worldbody.add_body(name="thumb_0", pos=[x0, spec.wrist_y_mm + 8.0, -r], quat=quat)
    parent.add_joint(name="thumb_cmc_opp", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 0.0, 1.0])
    parent.add_joint(name="thumb_cmc_flex", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0, 0.0, 0.0])
    body, lengths = parent, spec.thumb_mm
    for k, length in enumerate(lengths):
        if k > 0:
            body = body.add_body(name=f"thumb_{k}", pos=[0.0, lengths[k - 1], 0.0])
            body.add_joint(name=("thumb_mcp", "thumb_ip")[k - 1], type=mujoco.mjtJoint.mjJNT_HINGE,
                           axis=[1.0, 0.0, 0.0])
        body.add_geom(name=f"thumb_{k}_skin", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r * (1 - 0.1 * k), 0, 0],
                      fromto=[0.0, 0.0, 0.0, 0.0, length, 0.0], material="skin", **_SKIN)


class HandTwin:
    """The hand's scene compiled once, with its own ``MjData`` and stereo renderer.

    ``camera``: the palm pair (default :func:`default_hand_camera`); ``seed``: the sensor noise;
    ``board``: include the calibration board (parked out of view until posed)."""

    def __init__(self, spec: HandSpec | None = None, camera: CameraSpec | None = None, seed: int = 0,
                 board: bool = False) -> None:
        self.spec = spec or HandSpec()
        self.camera = camera or default_hand_camera(self.spec)
        self.seed = seed
        self.model = build_hand(self.spec, self.camera, board=board).compile()
        self.data = mujoco.MjData(self.model)
        self._renderer: Any = None
        self._hand_qadr = [self._qadr(j) for j in HAND_JOINTS]
        self._palm_qadr = [self._qadr(j) for j in palm_joint_names()]
        self._markers = [self._geom(f"marker_n{r}_{c}") for r in range(4) for c in range(4)]
        self.pose_deg = np.zeros(len(HAND_JOINTS))
        self.set_pose(self.pose_deg)
        self._rest_xyz = self.marker_xyz_mm()

    def _qadr(self, joint: str) -> int:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if jid < 0:
            raise ConfigError(f"hand: the model has no joint named '{joint}'")
        return int(self.model.jnt_qposadr[jid])

    def _geom(self, name: str) -> int:
        gid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise ConfigError(f"hand: the model has no geom named '{name}'")
        return int(gid)

    # ----- pose and ground truth --------------------------------------------------------------
    def set_pose(self, hand_deg: NDArray[np.float64]) -> None:
        """Pose the hand: (J,) hand joint angles (deg, :data:`HAND_JOINTS` order); the palm's joints
        follow (:func:`palm_angles`)."""
        q = np.asarray(hand_deg, dtype=float)
        palm = palm_angles(q, self.spec)
        self.data.qpos[self._hand_qadr] = np.radians(q)
        self.data.qpos[self._palm_qadr] = np.radians(palm)
        self.pose_deg = q.copy()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def set_gesture(self, name: str) -> None:
        """Pose the hand in gesture ``name`` (or ``rest``)."""
        self.set_pose(gesture_pose(name))

    def play(self, schedule: Schedule, t_s: float) -> None:
        """Pose the hand as ``schedule`` has it at ``t_s`` (s)."""
        self.set_pose(schedule.pose_at(t_s))

    def marker_xyz_mm(self) -> NDArray[np.float64]:
        """(16, 3) marker centres (palm frame = world, mm), row-major."""
        return np.array(self.data.geom_xpos[self._markers], dtype=float)

    def marker_dz_mm(self) -> NDArray[np.float64]:
        """(16,) marker displacement along the palm's rest normal (z) from the rest pose (mm)."""
        return np.asarray(self.marker_xyz_mm()[:, 2] - self._rest_xyz[:, 2])

    # ----- the cameras ----------------------------------------------------------------------------
    def capture(self) -> Frame:
        """Render the palm pair of the current pose; ``truth_mm`` the markers' positions and
        ``truth_dz_mm`` their displacements from the rest pose; ``volts`` is empty (a hand has none)."""
        t0 = time.monotonic()
        left, right = self._stereo().render(self.data)
        t1 = time.monotonic()
        return Frame(left, right, np.zeros(0), t0, t1, self.marker_xyz_mm(), self.marker_dz_mm())

    def render_board(self, pos_mm: NDArray[np.float64], quat: NDArray[np.float64],
                     frames: int = 1) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """The pair with the board (scene built with ``board=True``) posed at ``pos_mm``/``quat``
        (w, x, y, z) and the hand moved out of view; ``frames`` exposures averaged per view."""
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, BOARD_BODY)
        if bid < 0:
            raise ConfigError("hand: this scene has no board (HandTwin(board=True))")
        self._hide(True)
        try:
            set_board_pose(self.model, self.data, pos_mm, quat)
            left, right = self._stereo().render(self.data, frames=frames)
            return left, right
        finally:
            set_board_pose(self.model, self.data, _PARKED, np.array([1.0, 0.0, 0.0, 0.0]))
            self._hide(False)

    def _stereo(self) -> Any:
        """The palm pair's renderer (built on first use: a GL context)."""
        from metatwin.twin.render import StereoRenderer

        if self._renderer is None:
            rng = np.random.default_rng(self.camera.seed + self.seed)
            self._renderer = StereoRenderer(self.model, self.camera, rng, names=PALM_CAMERA_NAMES)
        return self._renderer

    def _hide(self, hidden: bool) -> None:
        """Move the whole hand 1 m below the scene while the board is posed, and back."""
        for name in _ROOTS:
            bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
            self.model.body_pos[bid, 2] += -1000.0 if hidden else 1000.0
        mujoco.mj_kinematics(self.model, self.data)

    def reset(self) -> None:
        """Back to the rest pose."""
        self.set_gesture(REST)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> HandTwin:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
