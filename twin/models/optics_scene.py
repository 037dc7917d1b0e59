"""The optics in the MuJoCo scene: gold node patches, the paper screen, the laser spots, the top camera.

Everything here is visual only (``contype = conaffinity = 0``, zero density), like the rest of the
scene (:mod:`metatwin.twin.models.scene`):

- :func:`add_patches`: one mocap body ``patch_<node>`` per node carrying a thin gold box of the
  patch's size, posed from the twin's node frames before every render (both stereo views see it);
- :func:`add_bench`: the screen (a white paper box whose lower face lies on the screen plane of
  :class:`~metatwin.core.optics.OpticalBench`), one mocap body ``spot_<laser>`` per beam with a
  flat, emissive ellipsoid in the laser's colour (each laser in a geom group of its own,
  ``SPOT_GROUP + k``, so the top camera can render one spot at a time), the camera ``top``
  behind the screen looking at it square on, and the checkerboard the screen's plane is
  calibrated with (mocap body ``screen_board``, parked out of view until
  :func:`board_pose_on_screen` lays it on the screen; larger squares than the stereo
  calibration's board, so that its pose is well determined over the whole screen).

The spots and the board's printed face lie ``SPOT_LIFT_MM`` above the screen plane, on the paper's
back, where the top camera sees the light that scatters through it.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.board import BoardSpec
from metatwin.core.optics import OpticalBench
from metatwin.core.samples import Sample

__all__ = [
    "BOARD_BODY",
    "LASER_RGB",
    "PAPER_MM",
    "PARKED",
    "SPOT_GROUP",
    "SPOT_LIFT_MM",
    "TOP_CAMERA",
    "add_bench",
    "add_patches",
    "board_pose_on_screen",
    "mat_to_quat",
    "park_spot",
    "pose_patches",
    "pose_spot",
    "set_board",
]

F64 = NDArray[np.float64]

TOP_CAMERA = "top"
#: the first geom group of the spots (laser k in SPOT_GROUP + k); MuJoCo has groups 0..5
SPOT_GROUP = 3
#: the paper's thickness (mm)
PAPER_MM = 0.1
#: height of the spots and of the laid board's printed face above the screen plane (mm): the paper's
#: back (PAPER_MM) and the board's plate (0.105 mm)
SPOT_LIFT_MM = PAPER_MM + 0.11
#: the spot ellipsoid's half-thickness (mm)
_SPOT_THIN_MM = 0.0005
_PATCH_THIN_MM = 0.0003  # the gold layer's half-thickness as drawn (mm)
#: where a hidden mocap body waits (below the backdrop, out of every view)
PARKED = np.array([0.0, 0.0, -1000.0])
BOARD_BODY = "screen_board"
_VISUAL_ONLY = {"contype": 0, "conaffinity": 0, "density": 0.0}

#: rendered colours of the laser spots (RGB 0..1)
LASER_RGB = {"red": (1.0, 0.0, 0.0), "green": (0.0, 1.0, 0.0), "blue": (0.0, 0.0, 1.0)}


def mat_to_quat(rot: F64) -> F64:
    """(4,) quaternion (w, x, y, z) of a rotation matrix (3, 3)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, dtype=float).reshape(-1))
    return q


def add_patches(spec: mujoco.MjSpec, sample: Sample) -> list[str]:
    """Mocap bodies ``patch_<node>`` with a gold square of ``sample.patch_mm``; returns their names
    (node order). Gold: yellow, specular and shiny (the mirror the lasers use)."""
    spec.add_material(name="gold", rgba=[0.95, 0.72, 0.30, 1.0], specular=0.9, shininess=0.9,
                      reflectance=0.0, emission=0.0)
    half = 0.5 * sample.sample.patch_mm
    names = []
    for node, (x, y) in zip(sample.node_names, sample.node_xy_mm, strict=True):
        body = spec.worldbody.add_body(name=f"patch_{node}", pos=[x, y, 0.0], mocap=True)
        body.add_geom(name=f"patch_{node}_gold", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[half, half, _PATCH_THIN_MM], pos=[0.0, 0.0, -_PATCH_THIN_MM], material="gold",
                      group=1, **_VISUAL_ONLY)
        names.append(body.name)
    return names


def pose_patches(model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str], centres_mm: F64,
                 rotations: F64) -> None:
    """Place the patch bodies at their gold faces' centres (K, 3) with rotations (K, 3, 3)."""
    for name, c, r in zip(names, np.asarray(centres_mm), np.asarray(rotations), strict=True):
        mid = _mocap(model, name)
        data.mocap_pos[mid] = c
        data.mocap_quat[mid] = mat_to_quat(r)


def add_bench(spec: mujoco.MjSpec, bench: OpticalBench, camera_fovy_deg: float, camera_size_px: tuple[int, int],
              laser_colors: Sequence[str], board: BoardSpec) -> list[str]:
    """The screen, one spot body per laser (``spot_<name>``, returned in the lasers' order), the
    camera ``top`` and the screen's checkerboard ``board`` (parked); sets the offscreen buffer to
    hold the top camera's image."""
    spec.add_material(name="paper", rgba=[0.5, 0.5, 0.5, 1.0], specular=0.0, shininess=0.0, reflectance=0.0,
                      emission=0.0)  # lit to ~half of full scale: the laser light adds without saturating
    scr = bench.screen
    n = scr.normal
    rot = np.column_stack([scr.u, scr.v, n])
    body = spec.worldbody.add_body(name="screen", pos=scr.centre_mm + 0.5 * PAPER_MM * n, quat=mat_to_quat(rot))
    body.add_geom(name="screen_paper", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[scr.half_u_mm, scr.half_v_mm, 0.5 * PAPER_MM], material="paper", group=1, **_VISUAL_ONLY)
    names = []
    for k, (laser, color) in enumerate(zip(bench.lasers, laser_colors, strict=True)):
        rgb = LASER_RGB[color]
        spec.add_material(name=f"laser_{laser.name}", rgba=[*rgb, 1.0], emission=1.0, specular=0.0,
                          shininess=0.0, reflectance=0.0)
        spot = spec.worldbody.add_body(name=f"spot_{laser.name}", pos=PARKED, mocap=True)
        spot.add_geom(name=f"spot_{laser.name}_light", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                      size=[bench.radius_mm, bench.radius_mm, _SPOT_THIN_MM], material=f"laser_{laser.name}",
                      group=SPOT_GROUP + k, **_VISUAL_ONLY)
        names.append(spot.name)
    pos, cam_rot = bench.camera_pose()
    spec.worldbody.add_camera(name=TOP_CAMERA, pos=pos, quat=mat_to_quat(cam_rot), fovy=camera_fovy_deg)
    _add_board(spec, board)
    w, h = camera_size_px
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, w)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, h)
    return names


def pose_spot(model: mujoco.MjModel, data: mujoco.MjData, name: str, bench: OpticalBench, centre_mm: F64,
              direction: F64) -> None:
    """Place spot body ``name`` where the beam along ``direction`` (3,) lands at ``centre_mm`` (3,) on
    the screen plane: the ellipse its cylinder cuts out of the plane, lifted onto the paper's back."""
    from metatwin.core.optics import spot_axes

    scr = bench.screen
    major, a, b = spot_axes(direction, scr, bench.radius_mm)
    n = scr.normal
    rot = np.column_stack([major, np.cross(n, major), n])
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{name}_light")
    model.geom_size[gid] = [a, b, _SPOT_THIN_MM]
    mid = _mocap(model, name)
    data.mocap_pos[mid] = np.asarray(centre_mm, dtype=float) + SPOT_LIFT_MM * n
    data.mocap_quat[mid] = mat_to_quat(rot)


def park_spot(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> None:
    """Hide spot body ``name`` (its beam does not reach the screen)."""
    data.mocap_pos[_mocap(model, name)] = PARKED


def board_pose_on_screen(bench: OpticalBench) -> tuple[F64, F64]:
    """Position (3,) and quaternion (4,) that lay the scene's checkerboard on the screen's back,
    centred, its x along the screen's ``u``, its printed face ``SPOT_LIFT_MM`` above the screen
    plane and facing the top camera."""
    scr = bench.screen
    rot = np.column_stack([scr.u, scr.v, scr.normal])
    return scr.centre_mm + SPOT_LIFT_MM * scr.normal, mat_to_quat(rot)


def set_board(model: mujoco.MjModel, data: mujoco.MjData, pos_mm: F64, quat: F64) -> None:
    """Pose the screen's checkerboard (``pos_mm`` (3,), ``quat`` (4,)); :data:`PARKED` hides it."""
    mid = _mocap(model, BOARD_BODY)
    data.mocap_pos[mid] = np.asarray(pos_mm, dtype=float)
    data.mocap_quat[mid] = np.asarray(quat, dtype=float) / np.linalg.norm(quat)


def _add_board(spec: mujoco.MjSpec, board: BoardSpec) -> None:
    """The screen's checkerboard (:class:`~metatwin.core.board.BoardSpec` frame): a white plate
    (top at z = -0.005 mm) and black squares (top at z = 0), parked."""
    spec.add_material(name="screen_board_white", rgba=[0.92, 0.92, 0.92, 1.0], emission=0.0, specular=0.0,
                      shininess=0.0, reflectance=0.0)
    spec.add_material(name="screen_board_black", rgba=[0.04, 0.04, 0.04, 1.0], emission=0.0, specular=0.0,
                      shininess=0.0, reflectance=0.0)
    body = spec.worldbody.add_body(name=BOARD_BODY, pos=PARKED, mocap=True)
    s = board.square_mm
    half_x = board.squares_x * s / 2 + board.margin_mm
    half_y = board.squares_y * s / 2 + board.margin_mm
    body.add_geom(name="screen_board_plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half_x, half_y, 0.05],
                  pos=[0.0, 0.0, -0.055], material="screen_board_white", group=1, **_VISUAL_ONLY)
    for i in range(board.squares_x):
        for j in range(board.squares_y):
            if board.is_black(i, j):
                body.add_geom(name=f"screen_board_sq_{i}_{j}", type=mujoco.mjtGeom.mjGEOM_BOX,
                              size=[s / 2, s / 2, 0.002], pos=[(i - (board.squares_x - 1) / 2) * s,
                                                               (j - (board.squares_y - 1) / 2) * s, -0.002],
                              material="screen_board_black", group=1, **_VISUAL_ONLY)


def _mocap(model: mujoco.MjModel, name: str) -> int:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        raise KeyError(f"model has no body named '{name}'")
    mid = int(model.body_mocapid[bid])
    if mid < 0:
        raise KeyError(f"body '{name}' is not a mocap body")
    return mid
