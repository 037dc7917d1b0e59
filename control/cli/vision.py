"""``metatwin calibrate`` and ``metatwin measure``: the stereo pipeline on the command line.

- ``metatwin calibrate --out FILE [--backend twin|rig] [--scene sample|hand] [--images DIR] [--sample S] ...``:
  board poses rendered by the twin's cameras, captured live from the rig's cameras (a prompt per
  pose), or read from a folder of image pairs; writes one OpenCV FileStorage YAML file, or refuses
  (exit 2, one line) when the RMS, the coverage or the spread of board tilts is poor. ``--scene
  hand`` calibrates the second pair, the palm cameras of a tracking run, with the palm rig's board
  (7 x 8 squares of 8 mm unless ``--square-mm`` says otherwise).
- ``metatwin measure LEFT RIGHT --calibration CAL --reference REFDIR [--sample S] [--json]``: node
  displacements (mm, node order of ``metatwin settle``) of a stereo pair against the flat reference
  pair ``REFDIR/left.png`` + ``REFDIR/right.png``; exit 1 when the frame is rejected as a whole.

The measure path never imports MuJoCo; the twin is loaded only for ``calibrate --backend twin``.
``metatwin bench vision`` lives in :mod:`metatwin.control.vision.bench` (dispatched by ``metatwin.control.cli.run``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.core.errors import ConfigError

DISTORTIONS = ("none", "k1", "k1k2", "full")  # metatwin.control.vision.calibration.DISTORTION_MODELS (cv2-free here)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    """Add this package's subcommands to the ``metatwin`` parser."""
    p = sub.add_parser("calibrate", help="stereo calibration from checkerboard poses (twin, rig cameras or files)")
    p.add_argument("--out", required=True, metavar="FILE", help="calibration file to write (OpenCV YAML)")
    p.add_argument("--backend", default="twin", choices=("twin", "rig"),
                   help="twin: render board poses; rig: live cameras, a prompt per pose (default twin)")
    p.add_argument("--images", metavar="DIR", help="calibrate from image pairs left_<tag>.png/right_<tag>.png")
    p.add_argument("--sample", default="4x4", help="sample preset whose twin cameras are calibrated (twin)")
    p.add_argument("--scene", default="sample", choices=("sample", "hand"),
                   help="which pair: the sample's (default) or the hand's palm cameras of a tracking run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="twin camera override, e.g. camera.width_px=640, camera.noise=off (repeatable)")
    p.add_argument("--poses", type=int, default=20, help="board poses (default 20)")
    p.add_argument("--frames-per-pose", type=int, default=8,
                   help="still frames averaged per pose (twin and rig; default 8)")
    p.add_argument("--seed", type=int, default=0, help="twin: seed of the board poses (default 0)")
    p.add_argument("--distortion", choices=DISTORTIONS, default=None,
                   help="free distortion terms (default: none for the twin, k1 for real images)")
    p.add_argument("--board", default="7x8", metavar="NXxNY", help="board squares (default 7x8, the paper's)")
    p.add_argument("--square-mm", type=float, default=None,
                   help="board square side in mm (default 2; 8 with --scene hand)")
    p.add_argument("--left", default="0", help="rig: left camera (device index, file or URL; default 0)")
    p.add_argument("--right", default="1", help="rig: right camera (default 1)")
    p.add_argument("--width", type=int, default=None, help="rig: requested frame width (px)")
    p.add_argument("--height", type=int, default=None, help="rig: requested frame height (px)")
    p.add_argument("--save-images", metavar="DIR", help="also save the pairs used, for a later --images run")
    p.add_argument("--max-rms", type=float, default=1.0, help="refuse above this reprojection RMS (px)")
    p.add_argument("--min-coverage", type=float, default=0.15,
                   help="refuse if the boards cover less of either image (fraction, default 0.15)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_calibrate)

    m = sub.add_parser("measure", help="node displacements of a stereo image pair against a flat reference")
    m.add_argument("left", help="left image file")
    m.add_argument("right", help="right image file")
    m.add_argument("--calibration", required=True, metavar="CAL", help="calibration file (metatwin calibrate)")
    m.add_argument("--reference", required=True, metavar="REFDIR",
                   help="folder with the flat reference pair left.png and right.png (or several pairs "
                        "left_<tag>.png/right_<tag>.png, averaged)")
    m.add_argument("--sample", default=None,
                   help="sample preset (default: the 'sample' of truth.json in REFDIR or next to LEFT)")
    m.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="sample geometry override, e.g. sample.length_mm=18 (repeatable)")
    m.add_argument("--json", action="store_true", help="print the result as JSON")
    m.set_defaults(func=_measure)


# ----- calibrate ---------------------------------------------------------------------------------


def _board(args: argparse.Namespace) -> Any:
    from metatwin.control.vision.board import BoardSpec

    parts = args.board.lower().split("x")
    if len(parts) != 2 or not all(x.isdigit() for x in parts):
        raise ConfigError(f"--board: expected squares as NXxNY (e.g. 7x8), got '{args.board}'")
    square = args.square_mm if args.square_mm is not None else 8.0 if args.scene == "hand" else 2.0
    return BoardSpec(int(parts[0]), int(parts[1]), float(square))


def _calibrate(args: argparse.Namespace) -> int:
    from metatwin.control.vision.board import BoardSpec
    from metatwin.control.vision.calibration import CalibrationLimits, calibrate_stereo, save_calibration

    if args.poses < 3:
        raise ConfigError(f"--poses must be at least 3, got {args.poses}")
    if args.frames_per_pose < 1:
        raise ConfigError(f"--frames-per-pose must be at least 1, got {args.frames_per_pose}")
    if not args.max_rms > 0 or not 0 <= args.min_coverage < 1:
        raise ConfigError("--max-rms must be > 0 and --min-coverage in [0, 1)")
    board = _board(args)
    out = Path(args.out)
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: folder {out.parent} does not exist")
    camera = None
    if args.images:
        pairs = _pairs_from_folder(args.images)
        source, distortion, thorough = f"images in {args.images}", args.distortion or "k1", True
    elif args.backend == "twin" and args.scene == "hand":
        pairs, camera = _pairs_from_hand(args, board)
        distortion = args.distortion or ("none" if camera.k1 == 0 and camera.k2 == 0 else "k1k2")
        source, thorough = "twin palm cameras (hand scene)", False
    elif args.backend == "twin":
        if board != BoardSpec():
            raise ConfigError("--board/--square-mm: the twin renders the paper's board (7x8 squares of 2 mm)")
        pairs, camera = _pairs_from_twin(args)
        distortion = args.distortion or ("none" if camera.k1 == 0 and camera.k2 == 0 else "k1k2")
        source, thorough = f"twin cameras of {args.sample}", False
    else:
        pairs = _pairs_from_rig(args, board)
        source, distortion, thorough = f"rig cameras {args.left}, {args.right}", args.distortion or "k1", True
    if args.save_images:
        _save_pairs(args.save_images, pairs)
    limits = CalibrationLimits(max_rms_px=args.max_rms, min_coverage=args.min_coverage,
                               min_pairs=min(CalibrationLimits().min_pairs, max(3, args.poses)))
    cal = calibrate_stereo(pairs, board, distortion=distortion, limits=limits, thorough=thorough)
    save_calibration(out, cal)
    result = _calibration_summary(cal, len(pairs), source, distortion, str(out))
    if camera is not None:
        result["ideal_errors"] = _ideal_errors(cal, camera)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"calibrated from {source}: {cal.n_pairs} of {len(pairs)} pairs with the board in both views, "
          f"distortion '{distortion}'")
    print(f"reprojection RMS {cal.rms:.3f} px (left {cal.rms_left:.3f}, right {cal.rms_right:.3f}); coverage "
          f"{cal.coverage_left:.0%} / {cal.coverage_right:.0%}; baseline {cal.baseline_mm:.3f} mm")
    for side, k in (("left", cal.K_left), ("right", cal.K_right)):
        print(f"  {side:<5} fx {k[0, 0]:.2f}  fy {k[1, 1]:.2f}  cx {k[0, 2]:.2f}  cy {k[1, 2]:.2f} px")
    if camera is not None:
        e = result["ideal_errors"]
        print(f"vs the ideal pinhole: fx/fy/cx/cy within {e['max_intrinsics_error_pct']:.3f}%, rotation "
              f"{e['rotation_error_deg']:.4f} deg, baseline {e['baseline_error_pct']:+.3f}%")
    print(f"wrote {out}")
    return 0


def _pairs_from_folder(folder: str) -> list[tuple[np.ndarray, np.ndarray]]:
    from metatwin.control.vision.images import pair_folder, read_pair

    return [read_pair(a, b, role="calibration") for a, b in pair_folder(folder)]


def _pairs_from_twin(args: argparse.Namespace) -> tuple[list[tuple[np.ndarray, np.ndarray]], Any]:
    from metatwin.control.vision.twin_source import render_board_pairs
    from metatwin.core.overrides import apply_overrides, parse_assignments
    from metatwin.core.samples import get_sample
    from metatwin.twin.cameras import camera_for

    overrides = parse_assignments(args.set)
    sample = get_sample(args.sample)
    sample = apply_overrides(sample, {k: v for k, v in overrides.items() if not k.startswith("camera.")},
                             source="--set")
    camera = camera_for(sample, overrides)
    return render_board_pairs(sample, camera, args.poses, seed=args.seed,
                              frames_per_pose=args.frames_per_pose), camera


def _pairs_from_hand(args: argparse.Namespace, board: Any) -> tuple[list[tuple[np.ndarray, np.ndarray]], Any]:
    """Board poses rendered in the hand scene's palm pair (``--set camera.*``: that pair's overrides)."""
    from metatwin.control.tracking.hands import render_board_pairs
    from metatwin.core.overrides import apply_overrides, parse_assignments
    from metatwin.twin.hand import HAND_BOARD, default_hand_camera

    if (board.squares_x, board.squares_y, board.square_mm) != (HAND_BOARD.squares_x, HAND_BOARD.squares_y,
                                                               HAND_BOARD.square_mm):
        raise ConfigError("--board/--square-mm: the twin's hand scene renders the palm rig's board (7x8 squares "
                          f"of {HAND_BOARD.square_mm:g} mm)")
    overrides = parse_assignments(args.set)
    other = sorted(k for k in overrides if not k.startswith("camera."))
    if other:
        raise ConfigError(f"--set {other[0]}: with --scene hand only camera.* keys (the palm pair's) are allowed")
    camera = apply_overrides(default_hand_camera(), {k.removeprefix("camera."): v for k, v in overrides.items()},
                             source="--set camera")
    return render_board_pairs(camera, args.poses, seed=args.seed, frames_per_pose=args.frames_per_pose), camera


def _pairs_from_rig(args: argparse.Namespace, board: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    from metatwin.control.vision.collect import collect_pairs
    from metatwin.rig.cameras import CameraSpec, open_stereo

    def spec(text: str) -> CameraSpec:
        return CameraSpec(int(text) if text.isdigit() else text, args.width, args.height)

    with open_stereo(spec(args.left), spec(args.right)) as cams:
        def prompt(text: str) -> str:
            sys.stderr.write(text)
            sys.stderr.flush()
            line = sys.stdin.readline()
            if not line:
                raise EOFError
            return line

        return collect_pairs(cams, args.poses, board, prompt, sys.stderr, args.frames_per_pose)


def _save_pairs(folder: str, pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
    import cv2

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    for k, (left, right) in enumerate(pairs):
        for name, img in (("left", left), ("right", right)):
            path = d / f"{name}_{k:03d}.png"
            if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                raise ConfigError(f"--save-images: cannot write {path}")


def _calibration_summary(cal: Any, n_given: int, source: str, distortion: str, out: str) -> dict[str, Any]:
    return {
        "out": out, "source": source, "distortion": distortion, "pairs_given": n_given, "n_pairs": cal.n_pairs,
        "rms": cal.rms, "rms_left": cal.rms_left, "rms_right": cal.rms_right,
        "coverage_left": cal.coverage_left, "coverage_right": cal.coverage_right,
        "baseline_mm": cal.baseline_mm, "image_size": list(cal.image_size),
        "K_left": cal.K_left.tolist(), "K_right": cal.K_right.tolist(),
        "D_left": cal.D_left.ravel().tolist(), "D_right": cal.D_right.ravel().tolist(),
        "R": cal.R.tolist(), "T": cal.T.ravel().tolist(),
    }


def _ideal_errors(cal: Any, camera: Any) -> dict[str, float]:
    from metatwin.control.vision.twin_source import ideal_calibration

    ideal = ideal_calibration(camera)
    errs = {}
    for side, k in (("left", cal.K_left), ("right", cal.K_right)):
        for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
            errs[f"{name}_{side}_error_pct"] = float(100.0 * (k[i, j] / ideal.K_left[i, j] - 1.0))
    d_rot = cal.R @ ideal.R.T
    rot_deg = math.degrees(math.acos(float(np.clip((np.trace(d_rot) - 1.0) / 2.0, -1.0, 1.0))))
    return {**errs, "max_intrinsics_error_pct": max(abs(v) for v in errs.values()),
            "rotation_error_deg": rot_deg,
            "baseline_error_pct": float(100.0 * (cal.baseline_mm / ideal.baseline_mm - 1.0))}


# ----- measure -----------------------------------------------------------------------------------


def _measure_sample(args: argparse.Namespace) -> Any:
    from metatwin.control.vision.images import read_truth
    from metatwin.core.overrides import apply_overrides, parse_assignments
    from metatwin.core.samples import get_sample

    name = args.sample
    if name is None:
        for folder in (Path(args.reference), Path(args.left).parent):
            truth = read_truth(folder) if folder.is_dir() else None
            if truth is not None and isinstance(truth.get("sample"), str):
                name = truth["sample"]
                break
    if name is None:
        raise ConfigError("measure: --sample is needed (no truth.json with a 'sample' key in REFDIR or next to LEFT)")
    return apply_overrides(get_sample(name), parse_assignments(args.set), source="--set")


def _reference_pair(folder: str) -> tuple[np.ndarray, np.ndarray]:
    """REFDIR's flat pair: left.png + right.png, or the average of its left_<tag>/right_<tag> pairs."""
    from metatwin.control.vision.collect import average_images
    from metatwin.control.vision.images import frame_folder, pair_folder, read_pair

    d = Path(folder)
    if d.is_dir() and not (d / "left.png").is_file() and any(d.glob("left_*")):
        pairs = [read_pair(a, b, role="reference") for a, b in pair_folder(d)]
        return average_images([p[0] for p in pairs]), average_images([p[1] for p in pairs])
    left, right = frame_folder(d)
    return read_pair(left, right, role="reference")


def _measure(args: argparse.Namespace) -> int:
    from metatwin.control.vision.calibration import load_calibration
    from metatwin.control.vision.images import read_pair, read_truth
    from metatwin.control.vision.measure import make_reference, measure

    sample = _measure_sample(args)
    cal = load_calibration(args.calibration)
    flat = _reference_pair(args.reference)
    frame = read_pair(args.left, args.right)
    ref = make_reference(flat[0], flat[1], cal, sample)
    m = measure(frame[0], frame[1], cal, ref, sample)
    truth = read_truth(Path(args.left).parent)
    out: dict[str, Any] = {
        "sample": sample.name,
        "nodes": list(sample.node_names),
        "node_dz_mm": [float(z) if ok else None for z, ok in zip(m.dz_mm, m.valid, strict=True)],
        "valid": [bool(v) for v in m.valid],
        "residual_px": [float(r) if np.isfinite(r) else None for r in m.residual_px],
        "reasons": list(m.reasons),
        "n_valid": m.n_valid,
        "frame_error": m.frame_error,
    }
    if truth is not None and isinstance(truth.get("node_dz_mm"), list) and len(truth["node_dz_mm"]) == sample.n_nodes:
        t = np.asarray(truth["node_dz_mm"], dtype=float)
        err = (m.dz_mm - t)[m.valid]
        out["truth_node_dz_mm"] = t.tolist()
        out["error_rms_mm"] = float(np.sqrt(np.mean(err**2))) if err.size else None
        out["error_max_mm"] = float(np.max(np.abs(err))) if err.size else None
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for i, name in enumerate(sample.node_names):
            if m.valid[i]:
                print(f"{name}  {m.dz_mm[i]:+.4f} mm  residual {m.residual_px[i]:.3f} px")
            else:
                print(f"{name}  invalid: {m.reasons[i]}")
        line = f"{m.n_valid} of {sample.n_nodes} nodes valid"
        if out.get("error_rms_mm") is not None:
            line += f"; vs truth.json: RMS {out['error_rms_mm']:.4f} mm, max {out['error_max_mm']:.4f} mm"
        print(line)
        if m.frame_error:
            print(f"frame rejected: {m.frame_error}")
    return 1 if m.frame_error else 0
