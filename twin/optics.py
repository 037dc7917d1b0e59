"""The twin's optical bench: beams traced over its deformed patches, the screen seen by the top camera.

:class:`TwinOptics` belongs to one :class:`~metatwin.twin.backend.TwinBackend` (``attach_optics``):

- :meth:`TwinOptics.trace` traces every laser of the :class:`~metatwin.core.optics.OpticalBench`
  over the twin's patches as they are now (:meth:`TwinBackend.patch_poses`): the ground truth;
- :meth:`TwinOptics.capture` renders the top camera's image of the screen with each beam's spot
  where the trace puts it, and returns it with that truth (:class:`~metatwin.core.optics.ScreenFrame`);
- :meth:`TwinOptics.capture_board` renders the checkerboard laid on the screen (the screen's plane
  is calibrated from it, as on the bench).

Light adds: MuJoCo draws opaque geoms, so the screen is rendered without spots, then with each
spot alone (its laser's geom group), and each spot's footprint adds its laser's light
(``LASER_LEVEL`` grey levels in its colour's channel) to the bare screen, so overlapping spots
add up as on paper. The sum stays below saturation (the camera's exposure is set for the lasers),
then the sensor model of the top camera's :class:`~metatwin.twin.cameras.CameraSpec` applies.
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.board import BoardSpec
from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.optics import BeamTrace, OpticalBench, ScreenFrame, patches_from_poses
from metatwin.twin.cameras import CameraSpec
from metatwin.twin.models.optics_scene import (
    PARKED,
    SPOT_GROUP,
    TOP_CAMERA,
    board_pose_on_screen,
    park_spot,
    pose_spot,
    set_board,
)
from metatwin.twin.render import apply_sensor, distortion_map

__all__ = ["LASER_LEVEL", "TwinOptics"]

#: grey levels a laser's spot adds to the screen in its colour's channel (ideal render)
LASER_LEVEL = 110
_CHANNEL = {"red": 0, "green": 1, "blue": 2}
_BOARD_MSAA = 8  # samples per pixel of the board's render: unaliased corners (0.5% scale errors without)
_MASK_LEVEL = 24  # a pixel is in a spot's footprint where the spot's render differs by more (grey levels)


class TwinOptics:
    """The optical bench around one twin: lasers, screen, top camera (see the module doc).

    ``colors``: each laser's colour (``red``, ``green``, ``blue``); ``camera``: the top camera's
    intrinsics and sensor (its pose is the bench's); ``seed``: its sensor noise; ``board``: the
    checkerboard laid on the screen to calibrate its plane."""

    def __init__(self, twin: Any, bench: OpticalBench, camera: CameraSpec, seed: int = 0,
                 board: BoardSpec | None = None) -> None:
        for laser in bench.lasers:
            if laser.color not in _CHANNEL:
                raise ConfigError(f"optics: laser {laser.name}'s colour must be one of {', '.join(_CHANNEL)}, "
                                  f"got {laser.color!r}")
        self.twin = twin
        self.bench = bench
        self.camera = camera
        self.board = board or BoardSpec()
        self.rng = np.random.default_rng(seed + 7919)
        self._renderer: Any = None
        self._dmap = distortion_map(camera)
        self.spot_bodies: list[str] = []

    # ----- ground truth -------------------------------------------------------------------------
    def trace(self) -> list[BeamTrace]:
        """Every beam's path over the twin's patches now."""
        centres, rot = self.twin.patch_poses()
        return self.bench.trace(patches_from_poses(centres, rot, self.twin.sample.sample.patch_mm))

    # ----- images -------------------------------------------------------------------------------
    def capture(self) -> ScreenFrame:
        """The top camera's image of the screen now, with each beam's true spot (screen mm)."""
        traces = self.trace()
        model, data = self.twin._posed()
        for name, tr in zip(self.spot_bodies, traces, strict=True):
            if tr.ok:
                pose_spot(model, data, name, self.bench, tr.spot_world_mm, tr.reflected)
            else:
                park_spot(model, data, name)
        mujoco.mj_kinematics(model, data)
        t = time.monotonic()
        ideal = self._composite(model, data)
        image = apply_sensor(ideal, self.camera, self.rng, self._dmap)
        spots = np.array([tr.spot_mm if tr.ok else np.full(2, np.nan) for tr in traces])
        return ScreenFrame(image, t, spots, tuple(tr.status for tr in traces))

    def capture_board(self, frames: int = 16) -> NDArray[np.uint8]:
        """The top camera's image of the checkerboard laid on the screen (no spots), the mean of
        ``frames`` exposures (the board is still)."""
        model, data = self.twin._posed()
        for name in self.spot_bodies:
            park_spot(model, data, name)
        pos, quat = board_pose_on_screen(self.bench)
        set_board(model, data, pos, quat)
        mujoco.mj_kinematics(model, data)
        samples = model.vis.quality.offsamples
        model.vis.quality.offsamples = _BOARD_MSAA  # anti-aliased as real optics blur its edges
        w, h = self.camera.image_size
        try:
            with mujoco.Renderer(model, h, w) as renderer:
                option = mujoco.MjvOption()
                for k in range(len(self.bench.lasers)):
                    option.geomgroup[SPOT_GROUP + k] = 0
                renderer.update_scene(data, camera=TOP_CAMERA, scene_option=option)
                ideal = np.asarray(renderer.render(), dtype=np.uint8)
            acc = np.zeros(ideal.shape, dtype=np.float64)
            for _ in range(frames):
                acc += apply_sensor(ideal, self.camera, self.rng, self._dmap)
            return np.asarray(np.clip(np.rint(acc / frames), 0, 255), dtype=np.uint8)
        finally:
            model.vis.quality.offsamples = samples
            set_board(model, data, PARKED, np.array([1.0, 0.0, 0.0, 0.0]))
            mujoco.mj_kinematics(model, data)

    def _render(self, model: mujoco.MjModel, data: mujoco.MjData, visible: tuple[int, ...]) -> NDArray[np.uint8]:
        if self._renderer is None:
            w, h = self.camera.image_size
            try:
                self._renderer = mujoco.Renderer(model, h, w)
            except Exception as exc:
                raise DeviceError(f"render: cannot create an offscreen GL context ({exc}); set MUJOCO_GL=egl") from exc
            self._option = mujoco.MjvOption()
            self._cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, TOP_CAMERA)
        opt = self._option
        opt.geomgroup[:] = 1
        for k in range(len(self.bench.lasers)):
            opt.geomgroup[SPOT_GROUP + k] = 1 if k in visible else 0
        self._renderer.update_scene(data, camera=self._cam, scene_option=opt)
        return np.asarray(self._renderer.render(), dtype=np.uint8)

    def _composite(self, model: mujoco.MjModel, data: mujoco.MjData) -> NDArray[np.uint8]:
        """The bare screen plus each spot's light in its laser's channel (see the module doc)."""
        base = self._render(model, data, visible=())
        out = base.astype(np.int16)
        for k, laser in enumerate(self.bench.lasers):
            alone = self._render(model, data, visible=(k,))
            mask = np.max(np.abs(alone.astype(np.int16) - base), axis=2) > _MASK_LEVEL
            out[..., _CHANNEL[laser.color]] += np.int16(LASER_LEVEL) * mask
        return np.asarray(np.clip(out, 0, 255), dtype=np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def line_profile_mm(twin: Any, line: str, near_chord_mm: float = 0.05) -> tuple[NDArray[np.float64],
                                                                               NDArray[np.float64]]:
    """The profile of row or column ``line`` (e.g. ``"row1"``) of a twin now: the positions along
    it (x for a row, y for a column; mm, reference) and the displacements from the 0 V state (mm)
    of its fine centre-line points that lie on its straight chord in the flat sample (within
    ``near_chord_mm``: the leads, the patch arms and every leg's crossing of the chord), sorted."""
    from metatwin.twin.pose import half_displacements, piece_displacements

    red = twin.reduced
    sample = twin.sample
    beams = {i for i, b in enumerate(sample.beams) if b.name.split(".")[0] == line}
    if not beams:
        raise ConfigError(f"profile: sample {sample.name} has no line '{line}' (row<r> or col<c>)")
    axis = 0 if line.startswith("row") else 1
    corot = hasattr(red, "pieces")
    refs = [pc.points for pc in red.pieces.pieces] if corot else [h.points for h in red.halves]
    owner = np.asarray(red.beam_of)

    def displacements(q: NDArray[np.float64], current: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        return piece_displacements(red, q, current) if corot else half_displacements(red, q, current)

    now = displacements(twin._displayed, twin._current)
    rest = displacements(twin._q_ref, np.zeros(len(sample.beams)))
    s_parts, dz_parts = [], []
    for h, ref in enumerate(refs):
        if int(owner[h]) not in beams:
            continue
        chord_axis = sample.beams[int(owner[h])].a_mm
        lateral = ref[:, 1 - axis] - chord_axis[1 - axis]
        keep = np.abs(lateral) <= near_chord_mm
        s_parts.append(ref[keep, axis])
        dz_parts.append(now[h][keep, 2] - rest[h][keep, 2])
    s = np.concatenate(s_parts)
    dz = np.concatenate(dz_parts)
    order = np.argsort(s, kind="stable")
    return s[order], dz[order]
