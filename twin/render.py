"""Offscreen (EGL) stereo rendering of the twin and the cameras' sensor model.

:class:`StereoRenderer` renders cameras ``left`` and ``right`` of a compiled scene (see
:mod:`metatwin.twin.models.scene`) and passes each image through :func:`apply_sensor`, the seeded noise
model of :class:`~metatwin.twin.cameras.CameraSpec`. :func:`ideal_intrinsics` and :func:`ideal_extrinsics`
convert MuJoCo's pinhole cameras to OpenCV conventions (DESIGN §3), the ground truth a
calibration must recover. :func:`save_frames` writes a rendered pair and its truth to a folder.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.twin.cameras import CAMERA_NAMES, CameraSpec

Image = NDArray[np.uint8]

_FLIP = np.diag([1.0, -1.0, -1.0])


class StereoRenderer:
    """Renders the stereo pair of a model; one instance per (model, camera spec).

    ``rng`` drives the sensor noise (seeded from ``camera.seed`` when not given); ``names``: the
    model's (left, right) cameras (default ``left``, ``right``: the sample's pair; a scene with a
    second rig names its own, e.g. the hand's ``palm_left``, ``palm_right``). Use as a context
    manager or call :meth:`close` to free the GL context.
    """

    def __init__(self, model: mujoco.MjModel, camera: CameraSpec, rng: np.random.Generator | None = None,
                 names: tuple[str, str] = CAMERA_NAMES):
        w, h = camera.image_size
        if w > model.vis.global_.offwidth or h > model.vis.global_.offheight:
            raise ConfigError(
                f"render: camera {w}x{h} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight} (visual/global offwidth)"
            )
        self._ids = []
        self.names = tuple(names)
        for name in self.names:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ConfigError(f"render: the model has no camera named '{name}' (see metatwin.twin.models.scene)")
            self._ids.append(int(cid))
        self.model = model
        self.camera = camera
        self.rng = rng if rng is not None else np.random.default_rng(camera.seed)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 1
        try:
            self._renderer = mujoco.Renderer(model, h, w)
        except Exception as exc:  # GL context creation failed: name the fix
            raise DeviceError(f"render: cannot create an offscreen GL context ({exc}); set MUJOCO_GL=egl") from exc
        self._distortion_map = distortion_map(camera)

    def render_ideal(self, data: mujoco.MjData, name: str) -> Image:
        """One camera's ideal (H, W, 3) RGB uint8 render (pinhole, no sensor model); ``name``:
        ``left``/``right`` or the model's own name of that camera."""
        side = CAMERA_NAMES.index(name) if name in CAMERA_NAMES else self.names.index(name)
        self._renderer.update_scene(data, camera=self._ids[side], scene_option=self._option)
        return np.asarray(self._renderer.render(), dtype=np.uint8)

    def render_view(self, data: mujoco.MjData, name: str, frames: int = 1) -> Image:
        """One camera's (H, W, 3) RGB uint8 frame, sensor model applied; ``frames`` > 1 gives the
        mean of that many exposures of the (still) scene, as a calibration of a board held still
        does. The mean of N exposures has the statistics of one exposure with N times the full
        well and sqrt(N) times the read noise (variance (S + r^2)/N), so it is drawn as that,
        at the cost of one frame."""
        ideal = self.render_ideal(data, name)
        camera = self.camera
        if frames > 1 and not camera.clean:
            camera = replace(camera, full_well_e=camera.full_well_e * frames,
                             read_noise_e=camera.read_noise_e * math.sqrt(frames))
        return apply_sensor(ideal, camera, self.rng, self._distortion_map)

    def render(self, data: mujoco.MjData, frames: int = 1) -> tuple[Image, Image]:
        """(left, right) RGB uint8 frames of the current state (call ``mj_forward`` first);
        ``frames``: exposures averaged per view (see :meth:`render_view`)."""
        return self.render_view(data, "left", frames), self.render_view(data, "right", frames)

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> StereoRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----- sensor model ----------------------------------------------------------------------------

DistortionMap = tuple[NDArray[np.float32], NDArray[np.float32]] | None


def distortion_map(camera: CameraSpec) -> DistortionMap:
    """Remap tables (map_x, map_y), each (H, W) float32, that turn an ideal pinhole image into one
    with radial distortion ``k1``, ``k2`` (OpenCV model, ideal intrinsics); None without one."""
    if camera.k1 == 0.0 and camera.k2 == 0.0:
        return None
    w, h = camera.image_size
    k = ideal_intrinsics(camera)
    d = np.array([camera.k1, camera.k2, 0.0, 0.0, 0.0])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    # each distorted output pixel samples the ideal image where its undistorted ray lands
    src = cv2.undistortPoints(pts, k, d, P=k).reshape(h, w, 2)
    return src[..., 0].astype(np.float32), src[..., 1].astype(np.float32)


def apply_sensor(
    ideal: Image, camera: CameraSpec, rng: np.random.Generator, dmap: DistortionMap = None
) -> Image:
    """Turn an ideal render (H, W, 3) uint8 into a sensor frame (H, W, 3) uint8.

    ``noise="off"``: returned unchanged. Otherwise: lens distortion (``dmap``), Gaussian blur
    (``blur_px`` sigma), exposure scaling (white = ``exposure`` x full well), shot noise (variance =
    signal in electrons, from the pixel's luminance) plus read noise (``read_noise_e``), one normal
    draw per pixel shared by the three channels (luminance noise), smoothed by a Gaussian of
    ``noise_corr_px`` (demosaicing) and renormalised to keep its variance, then quantised to 8 bits
    (signal and noise each rounded, the sum saturated at 0 and 255). Integer arithmetic after the
    draw: ~2x faster than float images.

    The normal draws come from OpenCV's generator (4x faster than numpy's at 1280x720), seeded
    for each frame from ``rng``, so a seeded ``rng`` gives the same frames.
    """
    if camera.clean:
        return ideal
    img: Any = ideal
    if dmap is not None:
        img = cv2.remap(img, dmap[0], dmap[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if camera.blur_px > 0:  # blurred in 8 bits (4x faster; rounding is << the noise)
        img = cv2.GaussianBlur(img, (0, 0), camera.blur_px)
    level_lut, sigma_lut = _sensor_luts(camera)
    # noise sigma from the pixel's luminance: one draw shared by the channels (luminance noise)
    sigma: Any = cv2.LUT(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), sigma_lut)
    h, w = img.shape[:2]
    z: Any = np.empty((h, w), np.float32)
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    cv2.randn(z, np.zeros(1), np.ones(1))
    if camera.noise_corr_px > 0:
        z = cv2.GaussianBlur(z, (0, 0), camera.noise_corr_px)
        z *= np.float32(_corr_gain(camera.noise_corr_px))
    noise = np.rint(cv2.multiply(sigma, z)).astype(np.int16)  # grey levels
    level = cv2.LUT(img, level_lut)  # exposed signal, grey levels (white = 255 x exposure), rounded
    out = cv2.add(level.astype(np.int16), cv2.merge([noise, noise, noise]))
    return np.asarray(np.clip(out, 0, 255), dtype=np.uint8)  # saturated at 0 and 255


def _sensor_luts(camera: CameraSpec) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Per input grey level (256,): the exposed signal (grey levels, rounded) and its noise sigma
    (grey levels): sqrt(signal_e + read_e^2) / (electrons per level), full well = 255 levels."""
    e_per_level = camera.full_well_e / 255.0
    level = np.arange(256, dtype=np.float64) * camera.exposure
    sigma = np.sqrt(level * e_per_level + camera.read_noise_e**2) / e_per_level
    return np.clip(np.rint(level), 0, 255).astype(np.uint8), sigma.astype(np.float32)


def _corr_gain(sigma_px: float) -> float:
    """Factor restoring unit variance to white noise smoothed by a Gaussian of ``sigma_px``."""
    r = math.ceil(4 * sigma_px)
    k = cv2.getGaussianKernel(2 * r + 1, sigma_px).ravel()
    return float(1.0 / math.sqrt(np.sum(k**2) ** 2))


# ----- MuJoCo camera -> OpenCV ---------------------------------------------------------------


def ideal_intrinsics(camera: CameraSpec) -> NDArray[np.float64]:
    """(3, 3) OpenCV camera matrix of MuJoCo's pinhole: fx = fy = (h/2)/tan(fovy/2),
    cx = (w-1)/2, cy = (h-1)/2 (px)."""
    w, h = camera.image_size
    f = camera.fx_px()
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def ideal_extrinsics(
    model: mujoco.MjModel, data: mujoco.MjData, name: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World -> OpenCV camera transform of camera ``name``: R (3, 3) = diag(1,-1,-1)·cam_xmatᵀ,
    t (3,) = -R·cam_xpos (mm). Call after ``mj_forward``."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        raise ConfigError(f"model has no camera named '{name}'")
    rot = _FLIP @ data.cam_xmat[cid].reshape(3, 3).T
    return rot, -rot @ data.cam_xpos[cid]


# ----- files -------------------------------------------------------------------------------------


def save_frames(directory: str | Path, left: Image, right: Image, truth: dict[str, Any]) -> None:
    """Write ``left.png``, ``right.png`` (RGB arrays, BGR on disk), ``stereo.png`` (the pair side by
    side at half size: the picture of the README) and ``truth.json`` into ``directory`` (created if
    needed). ``truth`` values may be numpy arrays."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    for name, img in (("left", left), ("right", right)):
        arr = np.asarray(img)
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise ConfigError(f"save_frames: {name} must be (H, W, 3) uint8 RGB, got {arr.shape} {arr.dtype}")
        path = out / f"{name}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)):
            raise DeviceError(f"save_frames: cannot write {path}")
    pair = np.hstack([np.asarray(left), np.asarray(right)])
    half = cv2.resize(pair, (pair.shape[1] // 2, pair.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if not cv2.imwrite(str(out / "stereo.png"), cv2.cvtColor(half, cv2.COLOR_RGB2BGR)):
        raise DeviceError(f"save_frames: cannot write {out / 'stereo.png'}")
    (out / "truth.json").write_text(json.dumps(_jsonable(truth), indent=2) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
