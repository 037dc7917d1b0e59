"""``metatwin calibrate``, ``metatwin measure`` and ``bench vision`` from the command line.

Small renders (640x480, few poses) keep these fast; the accuracy checks are in
``test_vision_calibration`` and ``test_vision_measure``.
"""

from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

from metatwin.control.cli import main
from metatwin.control.cli.vision import DISTORTIONS
from metatwin.control.vision.board import BoardSpec
from metatwin.control.vision.calibration import DISTORTION_MODELS, load_calibration, save_calibration
from metatwin.control.vision.collect import collect_pairs
from metatwin.control.vision.twin_source import ideal_calibration, render_board_pairs
from metatwin.core.samples import get_sample
from metatwin.rig.cameras import StereoShot
from metatwin.twin.cameras import default_camera
from metatwin.twin.models.scene import marker_rig_spec, set_node_positions
from metatwin.twin.render import StereoRenderer, save_frames

SAMPLE = get_sample("4x4")
SMALL = ["--set", "camera.width_px=640", "--set", "camera.height_px=480"]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def twin_cal(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 640x480 twin calibration made by the CLI, and the pairs it saved."""
    d = tmp_path_factory.mktemp("cal")
    code = main(["calibrate", "--backend", "twin", "--sample", "4x4", "--out", str(d / "cal.yml"), *SMALL,
                 "--poses", "12", "--frames-per-pose", "4", "--save-images", str(d / "pairs"), "--json"])
    assert code == 0
    return d / "cal.yml", d / "pairs"


def test_calibrate_twin_writes_the_file_and_reports(twin_cal: tuple[Path, Path]) -> None:
    cal = load_calibration(twin_cal[0])
    assert cal.image_size == (640, 480) and cal.n_pairs == 12
    ideal = ideal_calibration(replace(default_camera(SAMPLE), width_px=640, height_px=480))
    assert abs(cal.K_left[0, 0] / ideal.K_left[0, 0] - 1) < 0.01
    fs = cv2.FileStorage(str(twin_cal[0]), cv2.FILE_STORAGE_READ)
    assert all(not fs.getNode(k).empty() for k in ("K_left", "D_left", "K_right", "D_right", "R", "T",
                                                    "image_size", "rms"))
    fs.release()
    assert len(list(twin_cal[1].glob("left_*.png"))) == 12


def test_calibrate_from_an_image_folder(twin_cal: tuple[Path, Path], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "calibrate", "--images", str(twin_cal[1]), "--out", str(tmp_path / "c.yml"),
                        "--distortion", "none", "--json")
    assert code == 0
    res = json.loads(out)
    assert res["n_pairs"] == 12 and res["rms"] < 0.5 and res["image_size"] == [640, 480]
    np.testing.assert_allclose(load_calibration(tmp_path / "c.yml").K_left, load_calibration(twin_cal[0]).K_left,
                               rtol=2e-3)


def test_calibrate_refuses_and_writes_nothing(twin_cal: tuple[Path, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "refused.yml"
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(twin_cal[1].glob("*_00[0-5].png")):
        (few / p.name).write_bytes(p.read_bytes())
    code, _, err = _run(capsys, "calibrate", "--images", str(few), "--out", str(out_file),
                        "--distortion", "none", "--max-rms", "0.001")
    assert code == 2 and "reprojection RMS too high" in err and len(err.strip().splitlines()) == 1
    assert not out_file.exists()
    code, _, err = _run(capsys, "calibrate", "--images", str(tmp_path / "nowhere"), "--out", str(out_file))
    assert code == 2 and err.strip() == f"metatwin: error: --images {tmp_path / 'nowhere'}: no such folder"
    code, _, err = _run(capsys, "calibrate", "--out", str(out_file), "--board", "7by8")
    assert code == 2 and "--board: expected squares as NXxNY" in err


class _BoardCameras:
    """A stand-in for the rig's stereo cameras: serves rendered board pairs, a blank frame first."""

    def __init__(self, pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
        self.pairs = [(np.zeros_like(pairs[0][0]), np.zeros_like(pairs[0][1])), *pairs]
        self.pose = 0
        self.captures = 0
        self.closed = False

    def capture(self) -> StereoShot:
        left, right = self.pairs[min(self.pose, len(self.pairs) - 1)]
        self.captures += 1
        return StereoShot(left, right, 0.0, 0.0)

    def next_pose(self, _prompt: str) -> str:
        if self.captures:
            self.pose += 1
        return ""

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> _BoardCameras:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def test_rig_calibration_prompts_per_pose_and_retries_a_missed_board() -> None:
    camera = replace(default_camera(SAMPLE), width_px=640, height_px=480)
    pairs = render_board_pairs(SAMPLE, camera, 3, seed=3)
    cams = _BoardCameras(pairs)
    prompts: list[str] = []

    def prompt(text: str) -> str:
        prompts.append(text)
        return cams.next_pose(text)

    log = io.StringIO()
    got = collect_pairs(cams, 3, BoardSpec(), prompt, log, frames_per_pose=2)
    assert len(got) == 3 and len(prompts) == 4 and cams.captures == 8
    assert "board not found in the left and right view; try again" in log.getvalue()
    assert prompts[0].startswith("pose 1/3: put the 7x8 board")
    np.testing.assert_array_equal(got[0][0], pairs[0][0])
    stopped = collect_pairs(_BoardCameras(pairs), 3, BoardSpec(), lambda _: "q", io.StringIO())
    assert stopped == []


def test_calibrate_backend_rig_reads_the_cameras_and_stdin(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import metatwin.rig.cameras

    camera = replace(default_camera(SAMPLE), width_px=640, height_px=480)
    cams = _BoardCameras(render_board_pairs(SAMPLE, camera, 7, seed=4))
    cams.pose = 1  # no blank frame
    opened: list[tuple[object, object]] = []

    def fake_open(left: object, right: object) -> _BoardCameras:
        opened.append((left, right))
        return cams

    class Stdin(io.StringIO):
        def readline(self, size: int = -1, /) -> str:  # type: ignore[override]
            if cams.captures:
                cams.pose += 1
            cams.captures = 0
            return super().readline(size)

    monkeypatch.setattr(metatwin.rig.cameras, "open_stereo", fake_open)
    monkeypatch.setattr("sys.stdin", Stdin("\n" * 6))  # input ends after 6 poses
    code, out, err = _run(capsys, "calibrate", "--backend", "rig", "--left", "2", "--right", "/dev/video3",
                          "--poses", "7", "--frames-per-pose", "1", "--distortion", "none",
                          "--out", str(tmp_path / "rig.yml"))
    assert code == 0, err
    assert opened[0][0].source == 2 and opened[0][1].source == "/dev/video3"  # type: ignore[attr-defined]
    assert "input ended after 6 poses" in err and cams.closed
    assert "calibrated from rig cameras 2, /dev/video3: 6 of 6 pairs" in out
    assert load_calibration(tmp_path / "rig.yml").n_pairs == 6


def test_distortion_choices_match() -> None:
    assert DISTORTIONS == DISTORTION_MODELS


# ----- measure -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Flat reference and a deformed frame of a 640x480 marker rig, as --save-frames writes them."""
    d = tmp_path_factory.mktemp("frames")
    camera = replace(default_camera(SAMPLE), width_px=640, height_px=480, noise="off")
    save_calibration(d / "cal.yml", ideal_calibration(camera))
    spec, nodes = marker_rig_spec(SAMPLE, camera)
    model = spec.compile()
    data = mujoco.MjData(model)
    flat = np.column_stack([SAMPLE.node_xy_mm, np.zeros(SAMPLE.n_nodes)])
    dz = np.linspace(-2.0, 2.0, SAMPLE.n_nodes)
    with StereoRenderer(model, camera) as renderer:
        for name, z in (("ref", np.zeros(SAMPLE.n_nodes)), ("frame", dz)):
            pos = flat.copy()
            pos[:, 2] = z
            set_node_positions(model, data, nodes, pos)
            left, right = renderer.render(data)
            save_frames(d / name, left, right, {"sample": "4x4", "nodes": list(SAMPLE.node_names),
                                                "node_dz_mm": z.tolist()})
    return {"dir": d, "cal": d / "cal.yml", "ref": d / "ref", "frame": d / "frame"}


def test_measure_prints_node_dz_in_settle_order(frames: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    f = frames["frame"]
    code, out, err = _run(capsys, "measure", str(f / "left.png"), str(f / "right.png"), "--calibration",
                          str(frames["cal"]), "--reference", str(frames["ref"]), "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["sample"] == "4x4" and res["nodes"] == list(SAMPLE.node_names)
    assert res["valid"] == [True] * 16 and res["frame_error"] == ""
    np.testing.assert_allclose(res["node_dz_mm"], np.linspace(-2.0, 2.0, 16), atol=0.01)
    assert all(r < 0.5 for r in res["residual_px"]) and res["error_rms_mm"] < 0.005
    code, out, _ = _run(capsys, "measure", str(f / "left.png"), str(f / "right.png"), "--calibration",
                        str(frames["cal"]), "--reference", str(frames["ref"]), "--sample", "4x4")
    first = out.splitlines()[0].split()
    assert code == 0 and first[0] == "n0_0" and float(first[1]) == pytest.approx(-2.0, abs=0.01)
    assert "16 of 16 nodes valid; vs truth.json: RMS" in out


def test_measure_swapped_files_exit_1_with_every_node_invalid(
    frames: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    f = frames["frame"]
    code, out, _ = _run(capsys, "measure", str(f / "right.png"), str(f / "left.png"), "--calibration",
                        str(frames["cal"]), "--reference", str(frames["ref"]), "--json")
    res = json.loads(out)
    assert code == 1 and res["n_valid"] == 0 and res["node_dz_mm"] == [None] * 16
    assert "swapped cameras or wrong calibration" in res["frame_error"]


def test_measure_one_line_errors(frames: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f, cal, ref = frames["frame"], str(frames["cal"]), str(frames["ref"])
    cases = [
        ((str(f / "left.png"), str(tmp_path / "r.png"), "--calibration", cal, "--reference", ref),
         f"frame right image {tmp_path / 'r.png'}: no such file"),
        ((str(f / "left.png"), str(f / "right.png"), "--calibration", str(tmp_path / "c.yml"), "--reference", ref),
         f"calibration: no file {tmp_path / 'c.yml'}"),
        ((str(f / "left.png"), str(f / "right.png"), "--calibration", cal, "--reference", str(tmp_path)),
         f"reference {tmp_path}: missing left.png"),
        ((str(f / "left.png"), str(f / "truth.json"), "--calibration", cal, "--reference", ref),
         "not a readable image"),
        ((str(f / "left.png"), str(f / "right.png"), "--calibration", str(f / "truth.json"), "--reference", ref),
         "has no key 'K_left'"),  # FileStorage reads JSON too
    ]
    for argv, text in cases:
        code, _, err = _run(capsys, "measure", *argv)
        assert code == 2 and text in err and len(err.strip().splitlines()) == 1, err
    plain = tmp_path / "plain"
    plain.mkdir()
    for name in ("left.png", "right.png"):
        (plain / name).write_bytes((f / name).read_bytes())
    code, _, err = _run(capsys, "measure", str(plain / "left.png"), str(plain / "right.png"), "--calibration", cal,
                        "--reference", str(plain))
    assert code == 2 and "--sample is needed" in err


# ----- bench -------------------------------------------------------------------------------------


def test_bench_cycle_smoke() -> None:
    """The benchmark's cycle runs and measures (timings are the benchmark's business, not a test's)."""
    from metatwin.control.vision.bench import RESOLUTIONS, cycle_times

    assert RESOLUTIONS == ((640, 480), (1280, 720), (1920, 1080))
    t = cycle_times(640, 480, repeats=1)
    assert set(t) == {"cycle_s", "capture_s", "detect_s", "dz_rms_error_mm"}
    assert t["cycle_s"] >= t["detect_s"] > 0 and t["dz_rms_error_mm"] < 0.2
