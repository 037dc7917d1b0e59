"""The stereo measurement on rendered scenes, against MuJoCo's ground truth.

A marker rig (one mocap body per node, see ``metatwin.twin.models.scene.marker_rig_spec``) places the node
markers exactly, so heights of up to ±5 mm need no physics; the truth is MuJoCo's body position.
The calibration here is the cameras' exact one (``ideal_calibration``), so these tests measure the
detection and triangulation; ``test_vision_calibration`` measures with calibrated cameras.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import cv2
import mujoco
import numpy as np
import pytest

from metatwin.control.vision.collect import average_images
from metatwin.control.vision.measure import Measurement, make_reference, measure
from metatwin.control.vision.surface import interpolate_surface, surface_knots
from metatwin.control.vision.twin_source import ideal_calibration
from metatwin.core.errors import MetatwinError
from metatwin.core.samples import get_sample
from metatwin.twin.cameras import default_camera
from metatwin.twin.models.scene import marker_rig_spec, node_positions, set_node_positions, set_occluder_pos
from metatwin.twin.render import StereoRenderer

SAMPLE = get_sample("4x4")


class Rig:
    """A rendered marker rig: pose the nodes, render, measure against the flat reference."""

    def __init__(self, noise: str, width: int = 1280, height: int = 720, seed: int = 0, ref_frames: int = 1):
        self.camera = replace(default_camera(SAMPLE), width_px=width, height_px=height, noise=noise, seed=seed)
        spec, self.nodes = marker_rig_spec(SAMPLE, self.camera, occluder=True)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.renderer = StereoRenderer(self.model, self.camera)
        self.cal = ideal_calibration(self.camera)
        self.flat = np.column_stack([SAMPLE.node_xy_mm, np.zeros(SAMPLE.n_nodes)])
        set_node_positions(self.model, self.data, self.nodes, self.flat)
        self.flat_truth = node_positions(self.model, self.data, self.nodes)
        frames = [self.renderer.render(self.data) for _ in range(ref_frames)]
        self.ref = make_reference(average_images([f[0] for f in frames]), average_images([f[1] for f in frames]),
                                  self.cal, SAMPLE)

    def frame(self, dz_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render the nodes at heights ``dz_mm``; returns left, right and the true dz (MuJoCo)."""
        pos = self.flat.copy()
        pos[:, 2] = dz_mm
        set_node_positions(self.model, self.data, self.nodes, pos)
        left, right = self.renderer.render(self.data)
        truth = node_positions(self.model, self.data, self.nodes)[:, 2] - self.flat_truth[:, 2]
        return left, right, truth

    def measure(self, dz_mm: np.ndarray) -> tuple[Measurement, np.ndarray]:
        left, right, truth = self.frame(dz_mm)
        return measure(left, right, self.cal, self.ref, SAMPLE), truth


@pytest.fixture(scope="module")
def clean() -> Rig:
    return Rig("off")


@pytest.fixture(scope="module")
def noisy() -> Rig:
    return Rig("default", ref_frames=8)


def _errors(rig: Rig, n_frames: int, seed: int) -> tuple[np.ndarray, int]:
    rng = np.random.default_rng(seed)
    errs, n = [], 0
    for _ in range(n_frames):
        m, truth = rig.measure(rng.uniform(-5.0, 5.0, SAMPLE.n_nodes))
        assert not m.frame_error
        errs.append((m.dz_mm - truth)[m.valid])
        n += SAMPLE.n_nodes
    return np.concatenate(errs), n


def test_clean_1280x720_heights_within_5um_rms_over_5mm(
    clean: Rig, record_property: Callable[[str, object], None]
) -> None:
    err, n = _errors(clean, 6, seed=1)
    rms = float(np.sqrt(np.mean(err**2)))
    record_property("clean_dz_rms_mm", rms)
    print(f"clean 1280x720: dz RMS {rms * 1e3:.2f} um, max {np.abs(err).max() * 1e3:.2f} um, {err.size}/{n} valid")
    assert rms <= 0.005
    assert err.size >= 0.9 * n  # only markers hidden behind a neighbour's pad are left out


def test_default_noise_errors_are_noise_limited_and_unbiased(
    clean: Rig, noisy: Rig, record_property: Callable[[str, object], None]
) -> None:
    err, n = _errors(noisy, 10, seed=2)
    clean_err, _ = _errors(clean, 2, seed=3)
    rms, mean = float(np.sqrt(np.mean(err**2))), float(np.mean(err))
    clean_rms = float(np.sqrt(np.mean(clean_err**2)))
    record_property("noisy_dz_rms_mm", rms)
    record_property("noisy_dz_mean_mm", mean)
    print(f"default noise 1280x720: dz RMS {rms * 1e3:.1f} um, mean {mean * 1e3:+.2f} um, "
          f"{err.size}/{n} valid (clean RMS {clean_rms * 1e3:.2f} um)")
    assert 0.005 <= rms <= 0.06  # tens of um, as the paper's webcams (resolution 6 um, +-55 um)
    assert rms > 4 * clean_rms  # the noise, not the method, limits it
    assert abs(mean) <= rms / 5


def _occluded_node(rig: Rig, node: str, offset_mm: tuple[float, float]) -> Measurement:
    i = SAMPLE.node_names.index(node)
    x, y = SAMPLE.node_xy_mm[i]
    set_occluder_pos(rig.model, rig.data, np.array([x + offset_mm[0], y + offset_mm[1], 1.0]))
    try:
        m, _ = rig.measure(np.zeros(SAMPLE.n_nodes))
    finally:
        set_occluder_pos(rig.model, rig.data, np.array([0.0, 0.0, -1000.0]))
    return m


def test_an_occluded_marker_is_flagged_and_the_others_measured(clean: Rig) -> None:
    m = _occluded_node(clean, "n1_2", (0.0, 0.0))
    i = SAMPLE.node_names.index("n1_2")
    assert not m.valid[i] and "not found" in m.reasons[i]
    others = np.delete(np.arange(SAMPLE.n_nodes), i)
    assert m.valid[others].all() and np.max(np.abs(m.dz_mm[others])) < 0.005


def test_a_partly_hidden_marker_is_flagged(clean: Rig) -> None:
    disc = 0.2 * SAMPLE.pitch_x_mm
    # a grey plate (half side 0.83 mm) over ~1/4 of the disc, offset across the baseline (no parallax)
    m = _occluded_node(clean, "n1_1", (0.0, 0.83 + 0.3 * disc / 2))
    i = SAMPLE.node_names.index("n1_1")
    assert not m.valid[i] and "hidden" in m.reasons[i], m.reasons[i]
    assert m.n_valid == SAMPLE.n_nodes - 1


def test_a_marker_hidden_behind_a_higher_neighbour_is_flagged(clean: Rig) -> None:
    dz = np.zeros(SAMPLE.n_nodes)
    names = SAMPLE.node_names
    dz[names.index("n3_0")], dz[names.index("n3_1")] = -3.4, 4.7  # n3_1's pad covers n3_0 in the right view
    m, truth = clean.measure(dz)
    i = names.index("n3_0")
    assert not m.valid[i] and m.reasons[i] == "hidden behind n3_1 in the right view"
    assert abs(m.dz_mm[names.index("n3_1")] - truth[names.index("n3_1")]) < 0.005


def test_a_missing_marker_is_flagged(clean: Rig) -> None:
    pos = clean.flat.copy()
    i = SAMPLE.node_names.index("n0_3")
    pos[i] = [200.0, 0.0, 0.0]  # out of both views
    set_node_positions(clean.model, clean.data, clean.nodes, pos)
    left, right = clean.renderer.render(clean.data)
    m = measure(left, right, clean.cal, clean.ref, SAMPLE)
    assert not m.valid[i] and "not found" in m.reasons[i]
    assert m.n_valid == SAMPLE.n_nodes - 1 and not m.frame_error


def test_swapped_cameras_are_rejected_not_turned_into_a_shape(clean: Rig) -> None:
    left, right, _ = clean.frame(np.random.default_rng(4).uniform(-2.0, 2.0, SAMPLE.n_nodes))
    m = measure(right, left, clean.cal, clean.ref, SAMPLE)
    assert m.n_valid == 0 and np.all(np.isnan(m.dz_mm))
    assert "swapped cameras or wrong calibration" in m.frame_error
    flat_l, flat_r, _ = clean.frame(np.zeros(SAMPLE.n_nodes))
    with pytest.raises(MetatwinError, match="residual"):
        make_reference(flat_r, flat_l, clean.cal, SAMPLE)


def test_a_wrong_calibration_is_detected(clean: Rig) -> None:
    """A camera that moved after calibrating (right camera pitched by 1°) breaks the epipolar
    geometry; a calibration of other optics (fovy +10%) triangulates a grid of the wrong size."""
    tilt, _ = cv2.Rodrigues(np.array([np.radians(1.0), 0.0, 0.0]))
    moved = replace(clean.cal, R=tilt @ clean.cal.R, T=tilt @ clean.cal.T)
    other = ideal_calibration(replace(clean.camera, fovy_deg=1.1 * clean.camera.fovy_deg))
    flat_l, flat_r, _ = clean.frame(np.zeros(SAMPLE.n_nodes))
    with pytest.raises(MetatwinError, match=r"residual .* swapped cameras or wrong calibration"):
        make_reference(flat_l, flat_r, moved, SAMPLE)
    with pytest.raises(MetatwinError, match=r"grid is 1\.10.x the size of sample 4x4's; wrong calibration"):
        make_reference(flat_l, flat_r, other, SAMPLE)
    left, right, _ = clean.frame(np.random.default_rng(5).uniform(-2.0, 2.0, SAMPLE.n_nodes))
    ref_moved = replace(clean.ref, calibration_id=moved.fingerprint())
    m = measure(left, right, moved, ref_moved, SAMPLE)
    assert m.n_valid == 0 and "wrong calibration" in m.frame_error
    with pytest.raises(MetatwinError, match="another calibration"):
        measure(left, right, other, clean.ref, SAMPLE)


def test_reference_of_the_wrong_sample_is_refused(clean: Rig) -> None:
    flat_l, flat_r, _ = clean.frame(np.zeros(SAMPLE.n_nodes))
    with pytest.raises(MetatwinError, match="expected 9 node markers"):
        make_reference(flat_l, flat_r, clean.cal, get_sample("3x3-optical"))


def test_image_size_must_match_the_calibration(clean: Rig) -> None:
    left, right, _ = clean.frame(np.zeros(SAMPLE.n_nodes))
    with pytest.raises(MetatwinError, match="the calibration is for 1280x720"):
        measure(left[:-2], right[:-2], clean.cal, clean.ref, SAMPLE)


def test_device_twin_frames_amid_the_rods() -> None:
    """The real twin scene (rendered rods around every marker) at 640x480, clean."""
    from metatwin.control.vision.twin_source import open_twin_backend

    camera = replace(default_camera(SAMPLE), width_px=640, height_px=480, noise="off")
    cal = ideal_calibration(camera)
    with open_twin_backend(SAMPLE, camera) as twin:
        flat = twin.capture()
        ref = make_reference(flat.left, flat.right, cal, SAMPLE)
        twin.apply(np.array([3.0, 0, 0, 3.0, 0, 0, 0, 0, 3.0, 0, 0, 0, 0, 0, 0, 0]))
        frame = twin.capture()
    m = measure(frame.left, frame.right, cal, ref, SAMPLE)
    assert m.n_valid == SAMPLE.n_nodes
    assert np.abs(frame.truth_dz_mm).max() > 0.5
    assert np.sqrt(np.mean((m.dz_mm - frame.truth_dz_mm) ** 2)) < 0.005


def test_a_second_consistent_pairing_is_ruled_out_by_tracking_on_the_2x2_twin(tmp_path) -> None:
    """On the 2x2 scenario's twin near flat, a left and a right match of different features can
    pair into a second consistent height 3.5 mm away, so the full-range search flags a node
    'found twice' (on this serpentine every node of the flat frame; on a serpentine of another layout
    n1_1 or n1_0 in most frames of a scenario run, which stalls the experiment loop at 6.2%). The loop's measure
    (``metatwin.control.measurement.vision_measure``) searches each node within track_mm of its last valid
    position and counts only pairings inside that range: every node is measured."""
    from pathlib import Path

    from metatwin.control import plants
    from metatwin.control.measurement import vision_measure
    from metatwin.control.scenario import load_scenario
    from metatwin.control.vision.calibration import load_calibration

    scn = load_scenario(Path("scenarios/2x2_nonlinear.toml"),
                        {"measurement.source": "vision", "sim.model": "superelement"})
    s = get_sample(scn.sample)
    plant = plants.open_plant(scn, "twin")
    try:
        path = plants.calibration_for(scn, "twin", tmp_path)
        cal = load_calibration(path)
        loop_measure = vision_measure(plant, s, path)  # resets, references the flat state
        plant.reset()
        flats = [plant.capture() for _ in range(4)]
        ref = make_reference(average_images([f.left for f in flats]), average_images([f.right for f in flats]), cal, s)
        for volts in (np.zeros(s.n_ports), np.r_[0.0, 0.05, np.zeros(6)], np.r_[2.0, 0, 0, 2.0, 0, 0, 0, 0]):
            plant.apply(volts)
            frame = plant.capture()
            untracked = measure(frame.left, frame.right, cal, ref, s)
            reading = loop_measure(frame)
            assert reading.valid.all(), volts
            assert np.abs(reading.dz_mm - frame.truth_dz_mm).max() < 0.1, volts  # noise: ~0.03-0.06 mm here
            # the full-range search never returns the wrong pairing as valid: it flags the node
            ok = untracked.valid
            assert np.abs(untracked.dz_mm[ok] - frame.truth_dz_mm[ok]).max(initial=0.0) < 0.1, volts
            assert all(r.startswith("marker found twice") for r, v in zip(untracked.reasons, ok, strict=True) if not v)
    finally:
        plant.close()


# ----- the 441-point surface ---------------------------------------------------------------------


def test_surface_is_441_points_through_the_nodes_and_zero_at_the_clamps() -> None:
    dz = np.random.default_rng(6).uniform(-2.0, 2.0, SAMPLE.n_nodes)
    x, y, z = interpolate_surface(SAMPLE, dz)
    assert x.shape == y.shape == z.shape == (21, 21) and z.size == 441
    assert x[0, 0] == pytest.approx(-9.0) and x[0, -1] == pytest.approx(9.0) and y[-1, 0] == pytest.approx(9.0)
    for edge in (z[0], z[-1], z[:, 0], z[:, -1]):
        np.testing.assert_allclose(edge, 0.0, atol=1e-12)
    assert z.max() <= dz.max() + 1e-12 and z.min() >= dz.min() - 1e-12  # no overshoot between nodes
    xs, _, z6 = interpolate_surface(SAMPLE, dz, n=6)  # a grid through the nodes (pitch 3.6 mm)
    np.testing.assert_allclose(z6[1:5, 1:5].ravel(), dz, atol=1e-12)
    np.testing.assert_allclose(xs[1, 1:5], SAMPLE.node_xy_mm[:4, 0])


def test_surface_of_a_beam_array_continues_its_outer_beams_flat() -> None:
    beams = get_sample("1x8-beams")
    dz = np.linspace(0.1, 0.8, beams.n_nodes)
    _, y, z = surface_knots(beams, dz)
    assert y[0] == -beams.sample.width_mm / 2 and z[0, 1] == pytest.approx(dz[0]) and z[0, 0] == 0.0
    assert interpolate_surface(beams, dz)[2].shape == (21, 21)


def test_surface_refuses_bad_input() -> None:
    with pytest.raises(MetatwinError, match="expected 16 node displacements"):
        interpolate_surface(SAMPLE, np.zeros(9))
    with pytest.raises(MetatwinError, match="finite"):
        interpolate_surface(SAMPLE, np.full(16, np.nan))
