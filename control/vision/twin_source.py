"""Images from the twin for the stereo pipeline: rendered board poses and the ideal calibration.

This is the only module of :mod:`metatwin.control.vision` that imports the twin (and so MuJoCo); the rig
path never loads it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.vision.board import BoardSpec
from metatwin.control.vision.calibration import StereoCalibration
from metatwin.core.samples import Sample
from metatwin.twin.cameras import CAMERA_NAMES, CameraSpec

Image = NDArray[np.uint8]
_BOARD_MSAA = 8  # calibration renders are offline: anti-alias them like real optics do
_HIDDEN_Z_MM = -14.0  # node markers parked just above the backdrop while the board is posed


def board_poses(
    sample: Sample, camera: CameraSpec, n: int, rng: np.random.Generator, board: BoardSpec | None = None,
    tilt_deg: tuple[float, float] = (15.0, 40.0), height_mm: tuple[float, float] = (3.0, 20.0),
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """``n`` board poses (pos (3,) mm, quat (4,) w-x-y-z) fully inside both views.

    Centres over the sample (±30% of its size), 3–9 mm above it, tilted 8–30° about a random
    in-plane axis and spun by any angle about the normal (which exercises the corner reordering of
    ``canonical_corners``).
    """
    b = board or BoardSpec()
    corners = _board_outline(b)
    k = _ideal_k(camera)
    extr = [_world_to_cam(camera, name) for name in CAMERA_NAMES]
    w, h = camera.image_size
    half_h = camera.distance_mm * math.tan(math.radians(camera.fovy_deg) / 2.0)  # view at the sample
    half_w = half_h * w / h
    out: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
    for _ in range(500 * n):
        if len(out) == n:
            break
        pos = np.array([rng.uniform(-half_w, half_w), rng.uniform(-half_h, half_h), rng.uniform(*height_mm)])
        tilt = math.radians(rng.uniform(*tilt_deg))
        axis_az = rng.uniform(0.0, 2 * math.pi)
        spin = rng.uniform(-math.pi, math.pi)
        rot = _axis_angle(np.array([math.cos(axis_az), math.sin(axis_az), 0.0]), tilt) @ _axis_angle(
            np.array([0.0, 0.0, 1.0]), spin
        )
        world = corners @ rot.T + pos
        visible = True
        for r_wc, t_wc in extr:
            cam = world @ r_wc.T + t_wc
            px = cam @ k.T
            uv = px[:, :2] / px[:, 2:3]
            m = 0.03 * w
            if not (np.all(cam[:, 2] > 0) and np.all((uv[:, 0] > m) & (uv[:, 0] < w - m)
                                                    & (uv[:, 1] > m) & (uv[:, 1] < h - m))):
                visible = False
        if visible:
            out.append((pos, _mat_to_quat(rot)))
    return out


def render_board_pairs(
    sample: Sample, camera: CameraSpec, n_poses: int, seed: int = 0, frames_per_pose: int = 1
) -> list[tuple[Image, Image]]:
    """Render ``n_poses`` (left, right) RGB pairs of the posed board over a marker rig, each view
    the average of ``frames_per_pose`` noisy exposures (the board is still)."""
    import mujoco

    from metatwin.twin.models.scene import marker_rig_spec, set_board_pose, set_node_positions
    from metatwin.twin.render import StereoRenderer

    spec, nodes = marker_rig_spec(sample, camera, board=True)
    spec.visual.quality.offsamples = _BOARD_MSAA
    model = spec.compile()
    data = mujoco.MjData(model)
    hidden = np.column_stack([sample.node_xy_mm, np.full(sample.n_nodes, _HIDDEN_Z_MM)])
    set_node_positions(model, data, nodes, hidden)
    rng = np.random.default_rng(seed)
    pairs = []
    with StereoRenderer(model, camera, rng=np.random.default_rng(camera.seed + 1000 * seed)) as renderer:
        for pos, quat in board_poses(sample, camera, n_poses, rng):
            set_board_pose(model, data, pos, quat)
            pairs.append(renderer.render(data, frames=frames_per_pose))
    return pairs


def ideal_calibration(camera: CameraSpec) -> StereoCalibration:
    """The exact calibration of the twin's cameras (ideal pinhole, zero distortion; DESIGN §3)."""
    k = _ideal_k(camera)
    r_l, t_l = _world_to_cam(camera, "left")
    r_r, t_r = _world_to_cam(camera, "right")
    rot = r_r @ r_l.T
    return StereoCalibration(
        K_left=k, D_left=np.zeros((1, 5)), K_right=k.copy(), D_right=np.zeros((1, 5)), R=rot,
        T=(t_r - rot @ t_l).reshape(3, 1), image_size=camera.image_size,
    )


def _ideal_k(camera: CameraSpec) -> NDArray[np.float64]:
    from metatwin.twin.render import ideal_intrinsics

    return ideal_intrinsics(camera)


def _world_to_cam(camera: CameraSpec, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """OpenCV world -> camera (R (3, 3), t (3,)) from the camera spec: diag(1,-1,-1)·xmatᵀ."""
    from metatwin.twin.cameras import camera_pose

    pos, xmat = camera_pose(camera, name)
    rot = np.diag([1.0, -1.0, -1.0]) @ xmat.T
    return rot, -rot @ pos


def _board_outline(b: BoardSpec) -> NDArray[np.float64]:
    hx = b.squares_x * b.square_mm / 2 + b.margin_mm
    hy = b.squares_y * b.square_mm / 2 + b.margin_mm
    return np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])


def _axis_angle(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    a = axis / np.linalg.norm(axis)
    skew = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def _mat_to_quat(rot: NDArray[np.float64]) -> NDArray[np.float64]:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.reshape(-1))
    return q


def open_twin_backend(sample: Sample, camera: CameraSpec, seed: int = 0) -> Any:
    """A :class:`metatwin.twin.backend.TwinBackend` of ``sample`` seen by ``camera`` (default field, no
    perturbation), for the vision benchmark and tests."""
    from metatwin.twin.backend import open_twin

    return open_twin(sample, camera=camera, seed=seed)
