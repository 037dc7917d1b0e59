"""Stereo capture: grab both then retrieve, timestamps, settings, sizes; replay from files written by cv2."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.rig.backend import open_cameras
from metatwin.rig.cameras import CameraSpec, FolderReplay, StereoCamera, open_stereo, open_video_replay, parse_sources


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 0.001
        return self.t


class FakeCapture:
    """Logs calls into a shared list; serves BGR frames of ``shape``."""

    def __init__(self, name: str, log: list, shape=(48, 64, 3), opened: bool = True) -> None:
        self.name, self.log, self.shape, self.opened = name, log, shape, opened
        self.props: dict[int, float] = {}
        self.released = False

    def isOpened(self) -> bool:
        return self.opened

    def grab(self) -> bool:
        self.log.append(("grab", self.name))
        return True

    def retrieve(self):
        self.log.append(("retrieve", self.name))
        img = np.zeros(self.shape, np.uint8)
        img[..., 0] = 200  # blue in BGR
        return True, img

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def release(self) -> None:
        self.released = True


def test_grab_both_then_retrieve_both_with_timestamps():
    log: list = []
    made: dict = {}

    def factory(source):
        made[source] = FakeCapture(str(source), log)
        return made[source]

    specs = (CameraSpec(0, 64, 48, fps=30, exposure=-6), CameraSpec(2, 64, 48, fps=30, exposure=-6))
    with open_stereo(*specs, factory=factory, clock=Clock()) as cam:
        shot = cam.capture()
    assert log == [("grab", "0"), ("grab", "2"), ("retrieve", "0"), ("retrieve", "2")]
    assert shot.t_left_s < shot.t_right_s and shot.t_right_s - shot.t_left_s < 0.01
    assert shot.left.shape == (48, 64, 3) and shot.left[0, 0].tolist() == [0, 0, 200]  # RGB now
    props = made[0].props
    assert props[cv2.CAP_PROP_FRAME_WIDTH] == 64 and props[cv2.CAP_PROP_FRAME_HEIGHT] == 48
    assert props[cv2.CAP_PROP_FPS] == 30 and props[cv2.CAP_PROP_EXPOSURE] == -6
    assert props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0  # manual exposure (V4L2)
    assert made[0].released and made[2].released


def test_wrong_size_unopened_camera_and_bad_specs():
    log: list = []
    with open_stereo(CameraSpec(0, 1920, 1080), CameraSpec(1, 1920, 1080),
                     factory=lambda s: FakeCapture(str(s), log)) as cam:
        with pytest.raises(DeviceError, match=r"camera left 0 delivers 64x48 px, asked for 1920x1080 \(width x"):
            cam.capture()
    left = FakeCapture("0", log)
    with pytest.raises(DeviceError, match="camera 1 could not be opened"):
        open_stereo(CameraSpec(0), CameraSpec(1),
                    factory=lambda s: left if s == 0 else FakeCapture("1", log, opened=False))
    assert left.released  # the left camera is not leaked
    with pytest.raises(ConfigError, match=r"camera\.width must be a positive int"):
        CameraSpec(0, width=0)
    with open_stereo(CameraSpec(0, width=64), CameraSpec(1, height=50),
                     factory=lambda s: FakeCapture(str(s), log)) as cam:
        with pytest.raises(DeviceError, match=r"camera right 1 delivers 64x48 px, asked for anyx50"):
            cam.capture()
    cam = StereoCamera(FakeCapture("a", log), FakeCapture("b", log))
    cam.close()
    with pytest.raises(DeviceError, match="closed"):
        cam.capture()


def pair(level: int, shape=(48, 64)) -> tuple[np.ndarray, np.ndarray]:
    """A BGR left/right pair whose channels encode ``level``."""
    left = np.zeros((*shape, 3), np.uint8)
    left[..., 2] = level  # red
    right = np.zeros((*shape, 3), np.uint8)
    right[..., 1] = level  # green
    right[: shape[0] // 2] = 255  # and not the same picture
    return left, right


def test_folder_replay_of_png_pairs(tmp_path):
    for k in range(3):
        left, right = pair(50 * (k + 1))
        cv2.imwrite(str(tmp_path / f"left_{k:03d}.png"), left)
        cv2.imwrite(str(tmp_path / f"right_{k:03d}.png"), right)
    with FolderReplay(tmp_path, clock=Clock()) as replay:
        shots = [replay.capture() for _ in range(4)]
    assert [int(s.left[0, 0, 0]) for s in shots] == [50, 100, 150, 150]  # red channel, RGB; then held
    assert [int(s.right[-1, 0, 1]) for s in shots] == [50, 100, 150, 150]
    assert shots[0].right[0, 0].tolist() == [255, 255, 255]
    t = [s.t_left_s for s in shots]
    assert t == sorted(t) and all(s.t_left_s <= s.t_right_s for s in shots)
    looped = FolderReplay(tmp_path, loop=True)
    assert [int(looped.capture().left[0, 0, 0]) for _ in range(4)] == [50, 100, 150, 50]
    assert isinstance(open_cameras(str(tmp_path)), FolderReplay)

    single = tmp_path / "one"
    single.mkdir()
    left, right = pair(77)
    cv2.imwrite(str(single / "left.png"), left)
    cv2.imwrite(str(single / "right.png"), right)
    assert int(FolderReplay(single).capture().left[5, 5, 0]) == 77


def test_replay_folder_errors(tmp_path):
    with pytest.raises(ConfigError, match="replay folder not found"):
        FolderReplay(tmp_path / "nope")
    with pytest.raises(ConfigError, match=r"expected left\.png"):
        FolderReplay(tmp_path)
    cv2.imwrite(str(tmp_path / "left_000.png"), pair(1)[0])
    with pytest.raises(ConfigError, match=r"left_000\.png has no partner right_000\.png"):
        FolderReplay(tmp_path)
    (tmp_path / "right_000.png").write_bytes(b"not a png")
    with pytest.raises(DeviceError, match=r"right_000\.png: not a readable image"):
        FolderReplay(tmp_path).capture()


def write_video(path, levels, channel):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    assert w.isOpened()
    for level in levels:
        img = np.zeros((48, 64, 3), np.uint8)
        img[..., channel] = level
        w.write(img)
    w.release()


def test_video_replay_through_video_capture(tmp_path):
    levels = [40, 90, 140, 190]
    write_video(tmp_path / "l.avi", levels, 2)
    write_video(tmp_path / "r.avi", levels[::-1], 1)
    with open_video_replay(tmp_path / "l.avi", tmp_path / "r.avi", clock=Clock()) as cam:
        shots = [cam.capture() for _ in levels]
        with pytest.raises(DeviceError, match="end of the recording after 4 frames"):
            cam.capture()
    got_l = [float(s.left[..., 0].mean()) for s in shots]  # MJPG is lossy: within a few levels
    got_r = [float(s.right[..., 1].mean()) for s in shots]
    assert np.allclose(got_l, levels, atol=4) and np.allclose(got_r, levels[::-1], atol=4)
    assert all(s.left[..., 1:].mean() < 4 for s in shots)
    src = parse_sources(f"{tmp_path / 'l.avi'},{tmp_path / 'r.avi'}")  # LEFT,RIGHT files loop
    again = [float(src.capture().left[..., 0].mean()) for _ in range(6)]
    src.close()
    assert np.allclose(again, levels + levels[:2], atol=4)


def test_parse_sources_errors(tmp_path):
    with pytest.raises(ConfigError, match="expected a replay folder or LEFT,RIGHT"):
        parse_sources("")
    with pytest.raises(ConfigError, match="not a folder"):
        parse_sources(str(tmp_path / "x.avi"))
    with pytest.raises(ConfigError, match="exactly two sources"):
        parse_sources("0,1,2")
    with pytest.raises(DeviceError, match="could not be opened"):
        parse_sources(f"{tmp_path / 'missing_l.avi'},{tmp_path / 'missing_r.avi'}")
