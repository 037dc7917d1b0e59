"""The rig's two cameras, and replay sources that stand in for them.

:class:`StereoCamera` wraps two OpenCV ``VideoCapture`` objects (device index, file path or URL)
and captures near-simultaneously: ``grab()`` both (each stamped with ``time.monotonic``), then
``retrieve()`` both, so the two exposures are as close as the drivers allow; a camera that
delivers another size than the one asked for is an error, not a silent rescale. Two replay
sources stand in for the cameras: :class:`FolderReplay` replays image pairs from a folder
(``left_*.png``/``right_*.png`` pairs sorted by name, or ``DIR/left.png`` + ``DIR/right.png``),
and :func:`open_video_replay` two video files through the same ``VideoCapture`` code as the
cameras (rewinding at the end, or not). Every source returns :class:`StereoShot` with RGB uint8
images (OpenCV's BGR is converted here, once). :func:`parse_sources` turns the text a user
writes (``"0,1"``, ``"left.avi,right.avi"``, a folder) into a source. A second pair (the hand's
palm cameras of a tracking run) is opened the same way from its own text, and
:func:`check_distinct` refuses one that shares a camera with the first.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, DeviceError


@dataclass(frozen=True)
class StereoShot:
    """Two RGB uint8 images (H, W, 3) and their capture times (s, monotonic clock)."""

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    t_left_s: float
    t_right_s: float


class StereoSource(Protocol):
    """Anything that yields stereo shots; closing releases the devices or files."""

    def capture(self) -> StereoShot: ...

    def close(self) -> None: ...


class VideoCaptureLike(Protocol):
    """The part of :class:`cv2.VideoCapture` used here."""

    def isOpened(self) -> bool: ...

    def grab(self) -> bool: ...

    def retrieve(self) -> tuple[bool, Any]: ...

    def set(self, prop: int, value: float) -> bool: ...

    def release(self) -> None: ...


@dataclass(frozen=True)
class CameraSpec:
    """One camera: ``source`` is a device index, a file path or a URL; ``width``/``height`` (px),
    ``fps`` and ``exposure`` (driver units; ``None`` leaves the driver's automatic setting) are
    requested from the driver."""

    source: int | str
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    exposure: float | None = None

    def __post_init__(self) -> None:
        for key in ("width", "height"):
            value = getattr(self, key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value <= 0):
                raise ConfigError(f"camera.{key} must be a positive int (px), got {value!r}")
        if self.fps is not None and not self.fps > 0:
            raise ConfigError(f"camera.fps must be positive, got {self.fps!r}")


def _to_rgb(image: Any, which: str) -> NDArray[np.uint8]:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise DeviceError(f"{which} camera returned no uint8 image")
    if image.ndim == 2:
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_GRAY2RGB))
    if image.ndim == 3 and image.shape[2] == 3:
        return np.ascontiguousarray(image[:, :, ::-1])
    if image.ndim == 3 and image.shape[2] == 4:
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGRA2RGB))
    raise DeviceError(f"{which} camera returned an image of shape {image.shape}, expected (H, W, 3)")


def open_capture(
    spec: CameraSpec, factory: Callable[[Any], VideoCaptureLike] = cv2.VideoCapture
) -> VideoCaptureLike:
    """Open one camera and request its settings; DeviceError if it does not open."""
    cap = factory(spec.source)
    if not cap.isOpened():
        raise DeviceError(f"camera {spec.source!r} could not be opened")
    if spec.width is not None:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(spec.width))
    if spec.height is not None:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(spec.height))
    if spec.fps is not None:
        cap.set(cv2.CAP_PROP_FPS, float(spec.fps))
    if spec.exposure is not None:
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1.0)  # V4L2: manual exposure
        cap.set(cv2.CAP_PROP_EXPOSURE, float(spec.exposure))
    return cap


class StereoCamera:
    """Two captures used as a stereo pair; a context manager that releases both.

    ``sizes``: the (width, height) in px each camera must deliver (``None``, or a ``None``
    dimension: any); ``rewind``:
    at the end of a recording (a grab fails), seek both to frame 0 once and grab again (replay).
    """

    def __init__(self, left: VideoCaptureLike, right: VideoCaptureLike,
                 clock: Callable[[], float] = time.monotonic, *,
                 sizes: tuple[tuple[int | None, int | None] | None, tuple[int | None, int | None] | None]
                 = (None, None),
                 names: tuple[str, str] = ("left", "right"), rewind: bool = False) -> None:
        self._left, self._right = left, right
        self._clock = clock
        self._sizes = sizes
        self._names = names
        self._rewind = rewind
        self._closed = False
        self.frames = 0

    def _grab_both(self) -> tuple[bool, bool, float, float]:
        ok_l = self._left.grab()
        t_l = self._clock()
        ok_r = self._right.grab()
        t_r = self._clock()
        return ok_l, ok_r, t_l, t_r

    def capture(self) -> StereoShot:
        """Grab both, then retrieve both (near-simultaneous exposures)."""
        if self._closed:
            raise DeviceError("stereo camera is closed")
        ok_l, ok_r, t_l, t_r = self._grab_both()
        if not (ok_l and ok_r) and self._rewind and self.frames:
            for cap in (self._left, self._right):
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0.0)
            ok_l, ok_r, t_l, t_r = self._grab_both()
        if not (ok_l and ok_r):
            which = self._names[0] if not ok_l else self._names[1]
            end = f" (end of the recording after {self.frames} frames)" if self.frames else ""
            raise DeviceError(f"camera {which}: grab failed{end}")
        got_l, img_l = self._left.retrieve()
        got_r, img_r = self._right.retrieve()
        if not (got_l and got_r):
            raise DeviceError(f"camera {self._names[0] if not got_l else self._names[1]}: retrieve failed")
        left, right = _to_rgb(img_l, self._names[0]), _to_rgb(img_r, self._names[1])
        for img, size, name in ((left, self._sizes[0], self._names[0]), (right, self._sizes[1], self._names[1])):
            if size is not None and any(want is not None and want != got
                                        for want, got in zip(size, (img.shape[1], img.shape[0]), strict=True)):
                asked = "x".join("any" if d is None else str(d) for d in size)
                raise DeviceError(f"camera {name} delivers {img.shape[1]}x{img.shape[0]} px, asked for "
                                  f"{asked} (width x height)")
        self.frames += 1
        return StereoShot(left, right, t_l, t_r)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._left.release()
            self._right.release()

    def __enter__(self) -> StereoCamera:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _size(spec: CameraSpec) -> tuple[int | None, int | None] | None:
    if spec.width is None and spec.height is None:
        return None
    return (spec.width, spec.height)


def open_stereo(left: CameraSpec, right: CameraSpec,
                factory: Callable[[Any], VideoCaptureLike] = cv2.VideoCapture,
                clock: Callable[[], float] = time.monotonic, *, rewind: bool = False) -> StereoCamera:
    """Open both cameras (a video file path replays a recording through the same code)."""
    sizes = (_size(left), _size(right))
    cap_l = open_capture(left, factory)
    try:
        cap_r = open_capture(right, factory)
    except Exception:
        cap_l.release()
        raise
    return StereoCamera(cap_l, cap_r, clock, sizes=sizes, rewind=rewind,
                        names=(f"left {left.source!r}", f"right {right.source!r}"))


def open_video_replay(left: str | Path, right: str | Path, *, loop: bool = False,
                      clock: Callable[[], float] = time.monotonic) -> StereoCamera:
    """Replay two recorded videos frame by frame (``loop``: start again at the end, else the end
    is a :class:`DeviceError`)."""
    for path in (left, right):
        if not Path(path).is_file():
            raise ConfigError(f"{path}: replay video not found")
    return open_stereo(CameraSpec(str(left)), CameraSpec(str(right)), clock=clock, rewind=loop)


def _source(text: str) -> int | str:
    text = text.strip()
    return int(text) if text.isdigit() else text


def parse_sources(text: str, *, width: int | None = None, height: int | None = None, fps: float | None = None,
                  exposure: float | None = None) -> StereoSource:
    """A stereo source from text: a replay folder, or ``LEFT,RIGHT`` where each is a device index,
    a video file or a URL (files replay through VideoCapture, looping). ``width``/``height`` (px),
    ``fps`` and ``exposure`` are requested from both live cameras."""
    if not text.strip():
        raise ConfigError("cameras: expected a replay folder or LEFT,RIGHT (device index, video file or URL)")
    if "," not in text:
        if Path(text).is_dir():
            return FolderReplay(text)
        raise ConfigError(f"cameras '{text}': not a folder; expected a replay folder or LEFT,RIGHT "
                          "(device index, video file or URL each)")
    parts = text.split(",")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise ConfigError(f"cameras '{text}': expected exactly two sources, LEFT,RIGHT")
    left, right = (_source(p) for p in parts)
    files = [isinstance(x, str) and Path(x).is_file() for x in (left, right)]
    if all(files):
        return open_video_replay(str(left), str(right), loop=True)
    specs = [CameraSpec(x, width, height, fps, exposure) for x in (left, right)]
    return open_stereo(specs[0], specs[1])


def _devices(text: str) -> set[str]:
    """The devices, files and folders a source text names (resolved paths, device indices)."""
    out = set()
    for part in (p.strip() for p in text.split(",")):
        if part:
            out.add(part if part.isdigit() else str(Path(part).resolve()))
    return out


def check_distinct(first: str, second: str, first_key: str = "first", second_key: str = "second") -> None:
    """Refuse two stereo sources (texts for :func:`parse_sources`) that share a camera, file or
    folder: a second pair (the hand's, beside the sample's) needs cameras of its own."""
    shared = sorted(_devices(first) & _devices(second))
    if shared:
        raise ConfigError(f"{second_key} '{second}' shares {shared[0]!r} with {first_key} '{first}'; allowed: "
                          "cameras of its own")


def _read_rgb(path: Path) -> NDArray[np.uint8]:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DeviceError(f"{path}: not a readable image")
    return _to_rgb(image, str(path))


def replay_pairs(folder: str | Path) -> list[tuple[Path, Path]]:
    """The image pairs of a replay folder, in order; ConfigError if it holds none."""
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError(f"{root}: replay folder not found")
    if (root / "left.png").is_file() and (root / "right.png").is_file():
        return [(root / "left.png", root / "right.png")]
    lefts = sorted(root.glob("left_*.png"))
    pairs = []
    for left in lefts:
        right = left.with_name("right_" + left.name[len("left_"):])
        if not right.is_file():
            raise ConfigError(f"{root}: {left.name} has no partner {right.name}")
        pairs.append((left, right))
    if not pairs:
        raise ConfigError(f"{root}: expected left.png + right.png or left_*.png/right_*.png pairs")
    return pairs


class FolderReplay:
    """Replays a folder's image pairs in order; ``loop`` restarts at the end, otherwise the last
    pair is served again (a still scene)."""

    def __init__(self, folder: str | Path, *, loop: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.pairs = replay_pairs(folder)
        self._loop = loop
        self._clock = clock
        self._next = 0

    def capture(self) -> StereoShot:
        i = self._next
        if i >= len(self.pairs):
            i = 0 if self._loop else len(self.pairs) - 1
        self._next = i + 1
        left_path, right_path = self.pairs[i]
        left = _read_rgb(left_path)
        t_l = self._clock()
        right = _read_rgb(right_path)
        return StereoShot(left, right, t_l, self._clock())

    def close(self) -> None:
        self._next = 0

    def __enter__(self) -> FolderReplay:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class MonoCamera:
    """One camera on its own (the optics' top camera, which images the screen): ``capture()``
    grabs and retrieves one RGB uint8 frame (H, W, 3) and its time (s, monotonic clock); a frame
    of another size than ``size`` (width, height; None: any) is an error. A folder of images
    (``*.png``, sorted) replays them in turn, the last one again at the end (a still screen)."""

    def __init__(self, cap: VideoCaptureLike | None, *, size: tuple[int | None, int | None] | None = None,
                 name: str = "top", images: list[Path] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._cap, self._size, self._name, self._images, self._clock = cap, size, name, images or [], clock
        self._next = 0
        self._closed = False

    def capture(self) -> tuple[NDArray[np.uint8], float]:
        if self._closed:
            raise DeviceError(f"camera {self._name} is closed")
        if self._cap is None:
            i = min(self._next, len(self._images) - 1)
            self._next += 1
            return _read_rgb(self._images[i]), self._clock()
        if not self._cap.grab():
            raise DeviceError(f"camera {self._name}: grab failed")
        t = self._clock()
        ok, img = self._cap.retrieve()
        if not ok:
            raise DeviceError(f"camera {self._name}: retrieve failed")
        rgb = _to_rgb(img, self._name)
        if self._size is not None and any(want is not None and want != got for want, got in
                                          zip(self._size, (rgb.shape[1], rgb.shape[0]), strict=True)):
            raise DeviceError(f"camera {self._name} delivers {rgb.shape[1]}x{rgb.shape[0]} px, asked for "
                              f"{self._size[0]}x{self._size[1]}")
        return rgb, t

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._cap is not None:
                self._cap.release()

    def __enter__(self) -> MonoCamera:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_mono(text: str, *, width: int | None = None, height: int | None = None,
              factory: Callable[[Any], VideoCaptureLike] = cv2.VideoCapture) -> MonoCamera:
    """One camera from text: a device index, a video file or URL (OpenCV ``VideoCapture``), or a
    folder of ``*.png`` images replayed in name order."""
    if not str(text).strip():
        raise ConfigError("camera: expected a device index, a video file, a URL or an image folder")
    root = Path(str(text).strip())
    if root.is_dir():
        images = sorted(root.glob("*.png"))
        if not images:
            raise ConfigError(f"{root}: no *.png images to replay")
        return MonoCamera(None, images=images, name=str(root))
    spec = CameraSpec(_source(str(text)), width, height)
    return MonoCamera(open_capture(spec, factory), size=_size(spec), name=repr(spec.source))
