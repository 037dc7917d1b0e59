"""The scene around a device model: the stereo cameras, lights, backdrop, node markers, board.

:func:`add_scene` adds to an :class:`mujoco.MjSpec` (mm units, sample in the plane z = 0, centred
on the origin, rows along +x) everything the cameras need and nothing the physics sees: every geom
added here has ``contype = conaffinity = 0`` and zero density, so the device's dynamics are
unchanged. :func:`marker_rig_spec` builds a stand-in device (one mocap body per node) whose node
heights are set exactly, for tests and benchmarks of the stereo pipeline.

Markers (DESIGN §4): a bright, emissive, non-specular disc on a dark square pad, slightly above
the node body's origin, sizes scaled with the node pitch. The disc is a texture whose edge falls off
as a raised cosine over 30% of its radius: the renderer samples each pixel at its centre (no
supersampling; shadows and anti-aliasing are off, half the render time), so a hard-edged disc
aliases and its centroid jitters by ~0.05 px (measured), ~5 µm of height at 1280x720. The soft edge
stands in for the lens blur a real camera applies before its pixels sample the scene.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.board import BoardSpec
from metatwin.core.errors import ConfigError
from metatwin.core.samples import Sample
from metatwin.twin.cameras import CAMERA_NAMES, CameraSpec, camera_pose

BOARD_BODY = "board"
OCCLUDER_BODY = "occluder"
MARKER_Z_MM = 0.5  # marker pad above the node body's origin (mm): clear of the rods around the node
MARKER_TEXTURE_PX = 128  # side of the marker texture (px); mipmapped by the renderer
MARKER_EDGE_FRAC = 0.3  # width of the disc's soft edge, fraction of its radius
BACKDROP_Z_MM = -15.0  # below the lowest node at -5 mm and out of the cameras' depth of interest
_THIN_MM = 0.0005  # half-thickness of marker discs and board squares (mm)


def marker_diameters_mm(sample: Sample) -> tuple[float, float]:
    """(disc, pad) sizes (mm): disc diameter 0.2 of the smaller node pitch, in [0.4, 1.0] mm, on a
    dark square pad of side 2.3 discs (0.72 mm disc on a 1.66 mm pad for the 4x4 pitch of 3.6 mm)."""
    pitch = min(sample.pitch_x_mm, sample.pitch_y_mm)
    disc = float(np.clip(0.2 * pitch, 0.4, 1.0))
    return disc, 2.3 * disc


def add_scene(
    spec: mujoco.MjSpec,
    sample: Sample,
    camera: CameraSpec,
    node_bodies: Sequence[str],
    board: bool = False,
    occluder: bool = False,
) -> None:
    """Add cameras ``left``/``right``, lights, a dark backdrop, markers on ``node_bodies`` (one
    body per node, row-major, origin at the node), if ``board`` the mocap checkerboard ``board``
    and if ``occluder`` a mocap grey plate ``occluder`` (one pad wide, for tests of hidden
    markers); both parked out of view until posed. Sets the offscreen buffer to the camera size."""
    if len(node_bodies) != sample.n_nodes:
        raise ConfigError(
            f"add_scene: sample {sample.name} has {sample.n_nodes} nodes, got {len(node_bodies)} bodies"
        )
    _add_materials(spec)
    _add_marker_material(spec)
    _add_visual(spec, camera)
    for name in CAMERA_NAMES:
        pos, rot = camera_pose(camera, name)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        spec.worldbody.add_camera(name=name, pos=pos, quat=quat, fovy=camera.fovy_deg)
    spec.worldbody.add_light(
        name="scene_key", pos=[0.0, 0.0, 3.0 * camera.distance_mm], dir=[0.0, 0.0, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=False,
        diffuse=[0.5, 0.5, 0.5], specular=[0.0, 0.0, 0.0], ambient=[0.1, 0.1, 0.1],
    )
    half = 4.0 * camera.distance_mm  # one quad (grid spacing = half): 1 mm cells cost 10 ms a render
    spec.worldbody.add_geom(
        name="scene_backdrop", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half, half, half],
        pos=[0.0, 0.0, BACKDROP_Z_MM], material="scene_backdrop", **_VISUAL_ONLY,
    )
    _, pad = marker_diameters_mm(sample)
    for node, body_name in zip(sample.node_names, node_bodies, strict=True):
        body = spec.body(body_name)
        if body is None:
            raise ConfigError(f"add_scene: no body named '{body_name}' for node {node}")
        body.add_geom(
            name=f"marker_{node}", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[pad / 2, pad / 2, _THIN_MM], pos=[0.0, 0.0, MARKER_Z_MM],
            material="marker", **_VISUAL_ONLY,
        )
    if board:
        _add_board(spec, BoardSpec())
    if occluder:
        plate = spec.worldbody.add_body(name=OCCLUDER_BODY, pos=[0.0, 0.0, -1000.0], mocap=True)
        plate.add_geom(name="occluder_plate", type=mujoco.mjtGeom.mjGEOM_BOX,
                       size=[pad / 2, pad / 2, _THIN_MM], material="occluder", **_VISUAL_ONLY)


def marker_rig_spec(
    sample: Sample, camera: CameraSpec, board: bool = False, occluder: bool = False
) -> tuple[mujoco.MjSpec, list[str]]:
    """A stand-in device: one mocap body ``node_{name}`` per node at its flat position, plus the
    scene. Returns the spec and the node body names (row-major). Set heights with
    :func:`set_node_positions`; ground truth is ``data.xpos`` of those bodies."""
    spec = mujoco.MjSpec()
    spec.modelname = f"marker_rig_{sample.name}"
    names = []
    for node, (x, y) in zip(sample.node_names, sample.node_xy_mm, strict=True):
        body = spec.worldbody.add_body(name=f"node_{node}", pos=[x, y, 0.0], mocap=True)
        names.append(body.name)
    add_scene(spec, sample, camera, names, board=board, occluder=occluder)
    return spec, names


def set_node_positions(
    model: mujoco.MjModel, data: mujoco.MjData, node_bodies: Sequence[str], xyz_mm: NDArray[np.float64]
) -> None:
    """Place the mocap node bodies of a marker rig at ``xyz_mm`` (K, 3) and update kinematics."""
    xyz = np.asarray(xyz_mm, dtype=float)
    if xyz.shape != (len(node_bodies), 3):
        raise ConfigError(f"set_node_positions: expected shape ({len(node_bodies)}, 3), got {xyz.shape}")
    for name, p in zip(node_bodies, xyz, strict=True):
        data.mocap_pos[_mocap_id(model, name)] = p
    mujoco.mj_forward(model, data)


def set_board_pose(
    model: mujoco.MjModel, data: mujoco.MjData, pos_mm: NDArray[np.float64], quat: NDArray[np.float64]
) -> None:
    """Pose the checkerboard (board frame of :class:`BoardSpec`) at ``pos_mm`` (3,), ``quat`` (4,)
    (w, x, y, z) in the world and update kinematics."""
    mid = _mocap_id(model, BOARD_BODY)
    data.mocap_pos[mid] = np.asarray(pos_mm, dtype=float)
    q = np.asarray(quat, dtype=float)
    data.mocap_quat[mid] = q / np.linalg.norm(q)
    mujoco.mj_forward(model, data)


def set_occluder_pos(model: mujoco.MjModel, data: mujoco.MjData, pos_mm: NDArray[np.float64]) -> None:
    """Place the occluder plate (scene built with ``occluder=True``) at ``pos_mm`` (3,) world."""
    data.mocap_pos[_mocap_id(model, OCCLUDER_BODY)] = np.asarray(pos_mm, dtype=float)
    mujoco.mj_forward(model, data)


def node_positions(model: mujoco.MjModel, data: mujoco.MjData, node_bodies: Sequence[str]) -> NDArray[np.float64]:
    """Ground truth: (K, 3) world positions (mm) of the node bodies' origins."""
    ids = [_body_id(model, n) for n in node_bodies]
    return np.array(data.xpos[ids], dtype=float)


# ----- internals -------------------------------------------------------------------------------

_VISUAL_ONLY = {"contype": 0, "conaffinity": 0, "density": 0.0, "group": 1}


def _add_materials(spec: mujoco.MjSpec) -> None:
    table = {
        "occluder": ([0.35, 0.35, 0.35, 1.0], 0.3),
        "scene_backdrop": ([0.06, 0.06, 0.07, 1.0], 0.0),
        "board_white": ([0.92, 0.92, 0.92, 1.0], 0.9),
        "board_black": ([0.04, 0.04, 0.04, 1.0], 0.0),
    }
    for name, (rgba, emission) in table.items():
        spec.add_material(name=name, rgba=rgba, emission=emission, specular=0.0, shininess=0.0,
                          reflectance=0.0)


def marker_texture(size_px: int = MARKER_TEXTURE_PX, edge_frac: float = MARKER_EDGE_FRAC) -> NDArray[np.uint8]:
    """(size, size, 3) uint8 marker image: white disc of radius 1/2.3 of the half-side, edge
    falling off as a raised cosine over ``edge_frac`` of the radius (centred on it), black pad."""
    u = (np.arange(size_px) + 0.5) / size_px * 2.0 - 1.0
    r = np.hypot(*np.meshgrid(u, u))
    r0 = 1.0 / 2.3
    t = np.clip((r - r0 * (1.0 - edge_frac / 2.0)) / (edge_frac * r0), 0.0, 1.0)
    img = np.rint(255.0 * (0.5 + 0.5 * np.cos(np.pi * t))).astype(np.uint8)
    return np.repeat(img[:, :, None], 3, axis=2)


def _add_marker_material(spec: mujoco.MjSpec) -> None:
    tex = spec.add_texture(name="marker", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           width=MARKER_TEXTURE_PX, height=MARKER_TEXTURE_PX, nchannel=3)
    tex.data = marker_texture().tobytes()
    mat = spec.add_material(name="marker", rgba=[1.0, 1.0, 1.0, 1.0], emission=1.0, specular=0.0,
                            shininess=0.0, reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "marker"


def _add_visual(spec: mujoco.MjSpec, camera: CameraSpec) -> None:
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, camera.width_px)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, camera.height_px)
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 0
    # clip planes relative to the model extent: near 5 mm, far 20x the camera distance
    extent = 2.0 * camera.distance_mm
    spec.stat.extent = extent
    spec.visual.map.znear = 5.0 / extent
    spec.visual.map.zfar = 20.0 * camera.distance_mm / extent
    spec.visual.headlight.ambient = [0.15, 0.15, 0.15]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]


def _add_board(spec: mujoco.MjSpec, board: BoardSpec) -> None:
    """Mocap board: a white plate (top at z = -0.005 mm) and black squares (top at z = 0)."""
    body = spec.worldbody.add_body(name=BOARD_BODY, pos=[0.0, 0.0, -1000.0], mocap=True)
    s = board.square_mm
    half_x = board.squares_x * s / 2 + board.margin_mm
    half_y = board.squares_y * s / 2 + board.margin_mm
    body.add_geom(name="board_plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half_x, half_y, 0.05],
                  pos=[0.0, 0.0, -0.055], material="board_white", **_VISUAL_ONLY)
    for i in range(board.squares_x):
        for j in range(board.squares_y):
            if not board.is_black(i, j):
                continue
            x = (i - (board.squares_x - 1) / 2) * s
            y = (j - (board.squares_y - 1) / 2) * s
            body.add_geom(name=f"board_sq_{i}_{j}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[s / 2, s / 2, 0.002], pos=[x, y, -0.002],
                          material="board_black", **_VISUAL_ONLY)


def _body_id(model: mujoco.MjModel, name: str) -> int:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        raise ConfigError(f"model has no body named '{name}'")
    return int(bid)


def _mocap_id(model: mujoco.MjModel, name: str) -> int:
    mid = int(model.body_mocapid[_body_id(model, name)])
    if mid < 0:
        raise ConfigError(f"body '{name}' is not a mocap body")
    return mid
