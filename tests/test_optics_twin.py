"""The 3x3 optical twin: rigid gold patches in its mechanics, their poses, the screen seen by the
top camera and the spots found in its image."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from metatwin.control.optics.run import make_bench
from metatwin.control.optics.screen import Intrinsics, screen_map_from_board
from metatwin.control.optics.spots import detect_spots
from metatwin.control.scenario import load_scenario
from metatwin.core.samples import get_sample
from metatwin.twin.statics.patches import patch_added_mass_mg, patch_point_masses

SCENARIO = "scenarios/3x3_optical_a.toml"
DRIVE = np.array([1.2, 0.3, 1.0, 0.0, 0.8, 0.4, 1.5, 0.0, 0.2, 1.1, 0.6, 0.0])


@pytest.fixture(scope="module")
def twin():  # type: ignore[no-untyped-def]
    from metatwin.twin.backend import open_twin

    scn = load_scenario(SCENARIO)
    t = open_twin(get_sample("3x3-optical"))
    t.attach_optics(make_bench(scn.optics, t.sample), scn.optics.top_camera.spec(), scn.optics.screen.board())
    t.scenario = scn
    yield t
    t.close()


def test_patch_mass_by_hand() -> None:
    s = get_sample("3x3-optical")
    # gold 300 nm over 4 mm^2 (19.3 mg/mm^3) and the PI pad (7.5 um, 1.42 mg/mm^3) less the two
    # 160 um ribbons already crossing the square
    pad = 1.42 * 7.5e-3 * (4.0 - (2 * 2.0 * 0.16 - 0.16**2))
    assert patch_added_mass_mg(s) == pytest.approx(pad + 19.3 * 3e-4 * 4.0)
    assert sum(m for _, _, m in patch_point_masses(s)) == pytest.approx(9 * patch_added_mass_mg(s))


def test_patches_enter_the_mass_and_bond_the_crossings(twin) -> None:  # type: ignore[no-untyped-def]
    from metatwin.twin.dynamics_corot import lumped_mass_mg
    from metatwin.twin.patches import node_rotation_dofs
    from metatwin.twin.statics.superelement import line_mass_mg_per_mm

    red = twin.reduced
    s = twin.sample
    ribbon = line_mass_mg_per_mm(s) * sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
                                          for p in red.pieces.seg_points)
    # every piece's mass lumped on its ends: the ribbon's and the nine patches', exactly
    assert float(red.pieces.end_mass_mg.sum()) == pytest.approx(ribbon + 9 * patch_added_mass_mg(s), rel=1e-9)
    # the time response's mass matrix holds all of it but what sits on the clamped port ends
    clamped = sum(float(red.pieces.end_mass_mg[h, e]) for h in range(len(red.dof)) for e in (0, 1)
                  if red.dof[h, 6 * e] < 0)
    total = float(lumped_mass_mg(red).sum()) / 3.0  # the three translations of each lumped mass
    assert total == pytest.approx(ribbon + 9 * patch_added_mass_mg(s) - clamped, rel=1e-9)
    # the row and the column share each node's rotation (one patch, one frame)
    rot = node_rotation_dofs(red)
    for k, name in enumerate(s.node_names):
        for bi, b in enumerate(s.beams):
            rows = np.flatnonzero(red.beam_of == bi)
            if b.start == name:
                assert np.array_equal(red.dof[rows[0], 3:6], rot[k])
            if b.end == name:
                assert np.array_equal(red.dof[rows[-1], 9:12], rot[k])


def test_patch_is_rigid_and_posed_by_the_node_frame(twin) -> None:  # type: ignore[no-untyped-def]
    """Under a drive every patch edge (where the beams attach) sits where the node's frame carries
    it, node + R (edge - node), to 0.1 um: the patch arms do not bend."""
    from metatwin.twin.pose import piece_displacements
    from metatwin.twin.statics.patches import arm_vertices

    twin.reset()
    twin.apply(DRIVE)
    xyz, rot = twin.node_frames()
    assert np.allclose(np.einsum("kij,kil->kjl", rot, rot), np.eye(3)[None], atol=1e-12)
    red, s = twin.reduced, twin.sample
    disp = piece_displacements(red, twin._q, twin.beam_current_ma)
    k_of = {n: k for k, n in enumerate(s.node_names)}
    tilts = []
    for h, pc in enumerate(red.pieces.pieces):
        beam = s.beams[pc.beam]
        seg = red.pieces.seg_points[pc.beam]
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(seg, axis=0), axis=1))]
        i_a, i_b = arm_vertices(s, pc.beam, cum)
        for node, edge in ((beam.start, i_a), (beam.end, i_b)):
            if node in k_of and pc.first <= edge <= pc.last and edge not in (0, len(seg) - 1):
                k = k_of[node]
                j = edge - pc.first
                here = seg[edge] + disp[h][j]
                node0 = np.r_[s.node_xy_mm[k], 0.0]
                assert np.allclose(here, xyz[k] + rot[k] @ (seg[edge] - node0), atol=1e-4)
                tilts.append(float(np.degrees(np.arccos(rot[k][2, 2]))))
    # 12 node-to-node segments with two patch edges, 12 port-to-node ones with one: 36 edges, each
    # checked from both pieces that meet there (the arm and the free beam)
    assert len(tilts) == 2 * 36
    assert max(tilts) > 3.0  # the drive tilts the patches by degrees: the check is not trivial
    centres, _ = twin.patch_poses()
    assert np.allclose(centres, xyz + 0.00405 * rot[:, :, 2])  # the gold face: 3.75 um of PI and 0.3 um of gold


def test_spots_found_in_the_top_camera_image(twin, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The top camera's rendered frames: the spots found per colour, mapped by the board laid on the
    screen, lie within a tenth of the beam radius of the traced ones, apart and overlapping. On the
    rig the same reader runs on a camera: here a folder of these images replayed by MonoCamera (the
    board's still frames, then the spots) with the intrinsics from a file, the operator asked for
    the board and the lasers."""
    import os

    import cv2

    from metatwin.control.optics import run as optics_run
    from metatwin.control.optics.screen import save_intrinsics
    from metatwin.twin.render import ideal_intrinsics

    scn = twin.scenario
    cfg = scn.optics
    spec = cfg.top_camera.spec()
    intr = Intrinsics(ideal_intrinsics(spec), np.zeros(5), spec.image_size)
    board_image = twin.optics.capture_board()
    smap = screen_map_from_board(board_image, intr, cfg.screen.board())
    assert smap.rms_px < 0.3
    roi = smap.region(cfg.screen.width_mm / 2, cfg.screen.height_mm / 2)
    colors = [b.color for b in cfg.lasers]
    twin.reset()
    for volts in (None, DRIVE):
        if volts is not None:
            twin.apply(volts)
        frame = twin.capture_screen()
        assert frame.truth_status == ("hit", "hit")
        spots = detect_spots(frame.image, colors, roi)
        mm = smap.to_mm(np.array([s.centre_px for s in spots]))
        assert np.all(np.abs(mm - frame.truth_spots_mm) < cfg.radius_mm / 10), (mm, frame.truth_spots_mm)
    # the rig's path: the same images through a camera, the screen's plane from the board it shows
    cv2.imwrite(str(tmp_path / "000_board.png"), cv2.cvtColor(board_image, cv2.COLOR_RGB2BGR))
    for k in range(1, optics_run.BOARD_FRAMES):  # the still board, as many frames as the run averages
        os.link(tmp_path / "000_board.png", tmp_path / f"{k:03d}_board.png")
    cv2.imwrite(str(tmp_path / "100_spots.png"), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
    save_intrinsics(tmp_path / "top.yml", intr)
    rig_cfg = dataclasses.replace(cfg, top_camera=dataclasses.replace(cfg.top_camera, index=str(tmp_path),
                                                                      calibration=str(tmp_path / "top.yml")))
    asked: list[str] = []

    class Log:
        def text(self, message: str) -> None:
            asked.append(message)

    reader, rig_map, close = optics_run._spot_reader(scn, rig_cfg, None, Log(), asked.append)  # type: ignore[arg-type]
    try:
        reading = reader.read()
    finally:
        close()
    assert any("checkerboard" in a for a in asked) and any("lasers on" in a for a in asked)
    assert rig_map is not None and rig_map.rms_px < 0.3
    assert reading.truth_mm is None and np.all(reading.found)
    assert np.all(np.abs(reading.spots_mm - frame.truth_spots_mm) < cfg.radius_mm / 10)
    # overlapping spots: each colour's light adds in its own channel, so neither spot hides the other
    over = dataclasses.replace(twin.optics.bench, lasers=(twin.optics.bench.lasers[0],
                                                          dataclasses.replace(twin.optics.bench.lasers[0],
                                                                              name="green", color="green")))
    twin.optics.bench = over
    try:
        frame = twin.capture_screen()
        spots = detect_spots(frame.image, colors, roi)
        mm = smap.to_mm(np.array([s.centre_px for s in spots]))
        assert np.allclose(frame.truth_spots_mm[0], frame.truth_spots_mm[1])
        assert float(np.linalg.norm(mm[0] - mm[1])) < cfg.radius_mm / 10
        assert np.all(np.abs(mm - frame.truth_spots_mm) < cfg.radius_mm / 10)
    finally:
        twin.optics.bench = make_bench(cfg, twin.sample)


@pytest.mark.slow  # ~20 s: 12 anti-aliased renders and a calibration
def test_top_camera_intrinsics_from_tilted_boards(twin) -> None:  # type: ignore[no-untyped-def]
    """calibrate_intrinsics recovers the top camera's pinhole from rendered, noisy board poses."""
    import mujoco

    from metatwin.control.optics.screen import calibrate_intrinsics
    from metatwin.twin.models.optics_scene import PARKED, TOP_CAMERA, board_pose_on_screen, mat_to_quat, set_board
    from metatwin.twin.render import apply_sensor, ideal_intrinsics

    cfg = twin.scenario.optics
    spec = cfg.top_camera.spec()
    model, data = twin._posed()
    pos0, _ = board_pose_on_screen(twin.optics.bench)
    rng = np.random.default_rng(4)
    images = []
    model.vis.quality.offsamples = 8
    try:
        with mujoco.Renderer(model, spec.height_px, spec.width_px) as r:
            for _ in range(12):
                axis = rng.normal(size=3)
                axis[2] = 0.0
                axis /= np.linalg.norm(axis)
                ang = np.radians(rng.uniform(15, 35))
                k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
                rot = np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k
                shift = np.r_[rng.uniform(-8, 8, 2), rng.uniform(2, 12)]
                set_board(model, data, pos0 + shift, mat_to_quat(rot))
                mujoco.mj_kinematics(model, data)
                r.update_scene(data, camera=TOP_CAMERA)
                images.append(apply_sensor(np.asarray(r.render()), spec, rng))
    finally:
        model.vis.quality.offsamples = 0
        set_board(model, data, PARKED, np.array([1.0, 0.0, 0.0, 0.0]))
    cam = calibrate_intrinsics(images, cfg.screen.board())
    ideal = ideal_intrinsics(spec)
    assert cam.rms_px < 0.5
    assert abs(cam.K[0, 0] / ideal[0, 0] - 1) < 0.01 and abs(cam.K[1, 1] / ideal[1, 1] - 1) < 0.01
    assert np.all(np.abs(cam.K[:2, 2] - ideal[:2, 2]) < 4.0)


@pytest.mark.slow  # two more twins of the 3x3 (~30 s)
def test_patch_stiffness_is_rigid_enough() -> None:
    """Patch arms 10x stiffer than PATCH_STIFFNESS change the node heights and tilts by < 1e-4 mm
    and 1e-4 rad: the patch is rigid for the sample's loads."""
    from metatwin.twin.backend import open_twin
    from metatwin.twin.statics import patches

    out = []
    saved = patches.PATCH_STIFFNESS
    try:
        for factor in (saved, 10 * saved):
            patches.PATCH_STIFFNESS = factor
            t = open_twin(get_sample("3x3-optical"))
            t.apply(DRIVE)
            _, rot = t.node_frames()
            out.append((t.node_dz_mm(), rot[:, :, 2]))
    finally:
        patches.PATCH_STIFFNESS = saved
    assert np.max(np.abs(out[0][0] - out[1][0])) < 1e-4
    assert np.max(np.abs(out[0][1] - out[1][1])) < 1e-4

