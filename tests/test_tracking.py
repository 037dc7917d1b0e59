"""Tracking a moving hand (paper Fig. 5a): the loop on a fake hand and a fake plant, the stopping
rule, the warm start, lost markers and the lag; the scenario's [tracking] table; a run through
run_scenario with the twin's hand and fake plants."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_control_fake import FakePlant, true_coupling

from metatwin.control.broyden import BroydenConfig
from metatwin.control.coupling import LinearModel
from metatwin.control.evaluate import Evaluation, MeasuredPlant
from metatwin.control.experiment import ExperimentConfig
from metatwin.control.feasible import feasible_set
from metatwin.control.rrd import has_blueprint, read_rrd
from metatwin.control.run import run_scenario
from metatwin.control.scenario import load_scenario
from metatwin.control.tracking.hands import HandFrame
from metatwin.control.tracking.loop import FrameRule, StampedBackend, broyden_frame, track
from metatwin.control.tracking.palm import PalmMapping, palm_grid, truth_palm_measure
from metatwin.core.backend import Frame, Limits
from metatwin.core.errors import ConfigError
from metatwin.twin.gestures import GESTURES, minimum_jerk

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "4x4_hand_tracking.toml"
GAIN = 0.24  # sample mm per palm mm (3.6 / 15)


class FakeHand:
    """Palm frames without pictures: the markers' displacements are ``dz(t)`` (16,) (mm), and the
    markers in ``lost`` (frame index -> marker indices) are not seen."""

    live = False

    def __init__(self, dz_of_t, times, lost=None):
        self.dz_of_t, self.times, self.lost = dz_of_t, times, lost or {}
        self.xy = palm_grid().node_xy_mm

    def frames(self, fps):
        for k, t in enumerate(self.times):
            dz = np.asarray(self.dz_of_t(t), dtype=float)
            blank = np.zeros((4, 4, 3), np.uint8)
            frame = Frame(blank, blank, np.zeros(0), t, t, np.column_stack([self.xy, dz]), dz)
            yield HandFrame("rest" if k == 0 else "wave", float(t), frame, __import__("time").perf_counter())


def lossy_truth(lost):
    """The palm's ground truth with the markers of ``lost`` (frame time -> indices) invalid."""
    def palm(frame):
        r = truth_palm_measure(frame)
        bad = lost.get(round(frame.t_left_s, 6), ())
        valid = r.valid.copy()
        valid[list(bad)] = False
        return type(r)(np.where(valid, r.dz_mm, np.nan), valid, tuple("hidden" if not v else "" for v in valid),
                       r.xyz_mm)
    return palm


def reachable_palm(plant, fs, seed=0, n_gestures=3, period_s=2.0):
    """A palm whose scaled displacements are shapes the fake plant makes: its volts move by
    minimum jerk between random feasible drives (0.3-0.7 of the way from mid-range)."""
    rng = np.random.default_rng(seed)
    keys = [fs.centre_v] + [fs.project(fs.centre_v + rng.uniform(-1.5, 1.5, fs.n_ports)) for _ in range(n_gestures)]

    def volts(t):
        k = min(int(t // period_s), n_gestures - 1)
        s = float(minimum_jerk((t - k * period_s) / period_s))
        return keys[k] + s * (keys[k + 1] - keys[k])

    return (lambda t: plant.shape_mm(volts(t)) / GAIN), n_gestures * period_s


STATIC = FrameRule(0.005, 0.0, 15)  # the first frame's: the paper's static rule, 15 iterations
CAPPED = FrameRule(0.08, 0.0, 3)  # every later frame's: the target descent, 3 iterations


def _track(plant, model, fs, hand, palm, controller="broyden", response_ms=70.0, sink=None,
           first_rule=STATIC, rule=CAPPED):
    names = plant.sample.node_names
    return track(hand.frames(2.0), palm, PalmMapping(GAIN, 0.3 * 18.0), StampedBackend(plant), plant.measure,
                 model, fs, 18.0, names, controller=controller, rule=rule,
                 first_rule=first_rule, experiment=ExperimentConfig(), broyden=BroydenConfig(),
                 response_ms=response_ms, sink=sink)


@pytest.fixture()
def setup():
    plant = FakePlant(gain=1.25, alpha=0.08, scale_mm=1.5)  # 25% stronger than the model, and stiffening
    model = LinearModel("4x4", true_coupling(plant.sample), np.full(16, 2.0), np.zeros(16))
    fs = feasible_set(Limits(), [plant.net.current_matrix])
    return plant, model, fs


def test_frame_rule_is_the_papers_descent_or_the_cap():
    rule = FrameRule(0.08, 0.005, 3)

    def ev(loss, emax):
        z = np.zeros(16)
        return Evaluation(0, "iterate", z, z, z, np.ones(16, bool), z, loss, emax, emax, 0.0)

    assert rule.done(ev(0.08 * 1e-3, 0.01), 1e-3).startswith("f = ")
    assert rule.done(ev(0.081 * 1e-3, 0.01), 1e-3) == ""
    assert "max |e|" in rule.done(ev(0.5e-3, 0.004), 1e-3)
    assert FrameRule(0.08, 0.0, 3).done(ev(0.5e-3, 0.0001), 1e-3) == ""  # tolerance 0: off


def test_broyden_tracks_a_fake_hand_warm_from_the_last_frame(setup):
    plant, model, fs = setup
    dz, duration = reachable_palm(plant, fs)
    times = np.arange(0.0, duration + 1e-9, 0.5)
    # the first frame is a shape of its own (a cupped rest), reached from mid-range by the static rule
    first = dz(2.0)
    seen = []
    res = _track(plant, model, fs, FakeHand(lambda t: first if t == 0 else dz(t), times), truth_palm_measure,
                 sink=lambda name, ev, frame: seen.append(ev))
    assert len(res) == len(times)
    later = res[1:]
    assert max(r.iterations for r in later) <= 3  # the paper's cap after the first frame
    assert max(r.max_abs_error for r in later) < 0.02  # the paper's 2% of L
    assert res[0].max_abs_error < 0.005 and "0.005 f_start" in res[0].stop_reason
    # warm start: each frame's first evaluation is at the last frame's best volts
    firsts = np.cumsum([0] + [r.evaluations for r in res[:-1]])
    assert np.allclose(seen[0].requested_v, fs.centre_v)
    for prev, i in zip(res[:-1], firsts[1:], strict=True):
        assert np.allclose(seen[i].requested_v, prev.volts)
    # the Jacobian carries over: one step a frame lands closer than with J reset to C every frame
    one = FrameRule(1e-12, 0.0, 1)
    warm = _track(plant, model, fs, FakeHand(dz, times), truth_palm_measure, rule=one)[1:]
    cold = _track_cold(plant, model, fs, dz, times, one)
    assert sum(r.loss for r in warm) < 0.7 * sum(o.best.loss for o in cold)
    for r in res:
        assert 70.0 <= r.lag_ms <= 1e3 * r.wall_s + 70.0 + 1e-6  # capture -> final volts held, + response


def _track_cold(plant, model, fs, dz, times, rule):
    """Frames run one by one from the last volts with the Jacobian reset to C each time."""
    out = []
    volts = fs.centre_v
    for t in times[1:]:
        target = GAIN * dz(t)
        mp = MeasuredPlant(plant, plant.measure, fs, target, 18.0)
        o, _ = broyden_frame(mp, model.c_mm_per_v, model, volts, rule, BroydenConfig())
        volts = o.best.applied_v
        out.append(o)
    return out


def test_the_jacobian_update_meets_the_secant_of_its_last_step(setup):
    plant, model, fs = setup
    target = plant.shape_mm(fs.project(fs.centre_v + np.linspace(-1, 1, 16)))
    mp = MeasuredPlant(plant, plant.measure, fs, target, 18.0)
    out, jac = broyden_frame(mp, model.c_mm_per_v, model, fs.centre_v, FrameRule(1e-6, 0.0, 2), BroydenConfig())
    a, b = mp.history[-2], mp.history[-1]
    dv = b.applied_v - a.applied_v
    assert np.allclose(jac @ dv, b.dz_mm - a.dz_mm, atol=1e-9)  # J dv = du on the last step
    assert out.iterations == 2 and out.evaluations == 3


def test_slsqp_frames_keep_the_cap_and_a_lost_marker_is_left_out_and_reported(setup):
    plant, model, fs = setup
    dz, _ = reachable_palm(plant, fs, seed=1, n_gestures=1, period_s=1.0)
    times = np.array([0.0, 0.5, 1.0])
    lost = {0.5: (5,)}
    seen = []
    first = dz(1.0)  # the first frame (a shape of its own) has no 3-iteration cap
    res = _track(plant, model, fs, FakeHand(lambda t: first if t == 0 else dz(t), times), lossy_truth(lost),
                 controller="experiment", sink=lambda name, ev, frame: seen.append(ev))
    assert res[0].iterations > 3 and res[0].max_abs_error < 0.005
    assert [r.iterations <= 3 for r in res[1:]] == [True, True]
    assert all(r.evaluations <= 3 * 33 + 10 for r in res[1:])
    assert res[1].lost_markers == ("n1_1",) and res[2].lost_markers == ()
    # the frame of the lost marker never scored node n1_1; the others did
    frame1 = seen[res[0].evaluations: res[0].evaluations + res[1].evaluations]
    assert frame1 and all(not ev.valid[5] and np.isnan(ev.errors[5]) for ev in frame1)
    assert all(ev.valid[5] for ev in seen[res[0].evaluations + res[1].evaluations:])
    assert [ev.index for ev in seen] == list(range(len(seen)))  # numbered across the run


def test_a_frame_with_every_marker_lost_holds_the_sample(setup):
    plant, model, fs = setup
    times = np.array([0.0, 0.5])
    res = _track(plant, model, fs, FakeHand(lambda t: np.ones(16), times), lossy_truth({0.5: tuple(range(16))}))
    assert res[1].evaluations == 0 and len(res[1].lost_markers) == 16 and "lost" in res[1].stop_reason
    assert np.allclose(res[1].volts, res[0].volts)


def test_the_scenario_defaults_and_overrides():
    scn = load_scenario(SCENARIO)
    cfg = scn.tracking.config
    assert "hand" in scn.name and cfg.gestures == tuple(GESTURES) and len(cfg.gestures) == 8
    assert cfg.controller == "broyden" and cfg.source == "vision" and scn.measurement.source == "vision"
    assert (cfg.max_iterations, cfg.descent, cfg.pitch_mm) == (3, 0.08, 15.0)
    assert cfg.gain_for(3.6) == pytest.approx(0.24)
    scn = load_scenario(SCENARIO, {"tracking.controller": "experiment", "tracking.gestures": "index,grip",
                                   "tracking.fps": "4", "tracking.camera.width_px": "640"})
    cfg = scn.tracking.config
    assert (cfg.controller, cfg.gestures, cfg.fps) == ("experiment", ("index", "grip"), 4.0)
    assert dict(scn.tracking.camera) == {"width_px": 640}
    for key, value, match in (("tracking.controller", "hybrid", r"tracking.controller' got 'hybrid'; allowed: one of"),
                              ("tracking.gestures", "index,wave", r"tracking.gestures' got 'wave'; allowed: index"),
                              ("tracking.fps", "0", r"tracking.fps' got 0; allowed"),
                              ("tracking.colour", "1", r"unknown key 'tracking.colour'"),
                              ("tracking.camera.zoom", "2", r"unknown key 'tracking.camera.zoom'")):
        with pytest.raises(ConfigError, match=match):
            load_scenario(SCENARIO, {key: value})


def test_a_rig_tracking_run_without_palm_cameras_is_refused_before_anything_opens(tmp_path):
    scn = load_scenario(SCENARIO, {"hil.cameras": str(tmp_path)})
    with pytest.raises(ConfigError, match=r"tracking.cameras' is empty"):
        run_scenario(scn, backend="rig", rig_address="127.0.0.1:1", out_dir=tmp_path / "out", progress=None)
    scn = load_scenario(SCENARIO, {"hil.cameras": "0,1", "tracking.cameras": "1,2",
                                   "tracking.calibration": str(tmp_path / "hand.yml")})
    with pytest.raises(ConfigError, match=r"tracking.cameras '1,2' shares '1' with hil.cameras"):
        run_scenario(scn, backend="rig", rig_address="127.0.0.1:1", out_dir=tmp_path / "out", progress=None)
    assert not (tmp_path / "out").exists()


def test_a_tracking_run_writes_frames_summary_and_a_side_by_side_recording(tmp_path):
    scn = load_scenario(SCENARIO, {"measurement.source": "truth", "tracking.source": "truth",
                                   "tracking.gestures": "little", "tracking.camera.width_px": "320",
                                   "tracking.camera.height_px": "180", "tracking.rise_s": "0.5",
                                   "tracking.hold_s": "0", "tracking.release_s": "0.5"})
    plant, reference = FakePlant(gain=1.2, alpha=0.05, scale_mm=1.5), FakePlant()
    run = run_scenario(scn, out_dir=tmp_path, progress=None, plant=plant, reference=reference)
    s = run.summary
    assert {"gestures", "frames", "max_iterations", "max_abs_error", "rms_error", "mean_wall_s_per_frame",
            "controller"} <= set(s["tracking"])
    assert s["tracking"]["gestures"] == ["little"] and s["tracking"]["controller"] == "broyden"
    frames = s["frames"]
    assert len(frames) == s["tracking"]["frames"] == 3 and [f["t_s"] for f in frames] == [0.0, 0.5, 1.0]
    assert [f["gesture"] for f in frames] == ["rest", "little", "little"]
    for f in frames:
        assert {"gesture", "t_s", "iterations", "evaluations", "max_abs_error", "rms_error", "wall_s",
                "lag_ms"} <= set(f)
    assert frames[1]["target_peak_mm"] > 1.0  # the little finger's column rises on the sample
    assert s["tracking"]["max_iterations"] <= 3
    assert json.loads((tmp_path / "summary.json").read_text())["frames"] == json.loads(json.dumps(frames))
    assert (tmp_path / "hand_calibration.yml").is_file()
    assert has_blueprint(run.rrd)
    rows = read_rrd(run.rrd)
    entities = {r.entity for r in rows}
    for e in ("/hand/camera/left", "/hand/camera/right", "/hand/markers/measured", "/hand/markers/truth",
              "/tracking/shape/target", "/tracking/shape/measured", "/tracking/frame/errors/max_abs",
              "/tracking/frame/iterations", "/tracking/frame/lag_ms"):
        assert e in entities, e
    # hand and sample share the time timeline: each frame's palm images and its result sit at its t_s
    hand_t = sorted(r.times["time"] for r in rows if r.entity == "/hand/camera/left")
    result_t = sorted(r.times["time"] for r in rows if r.entity == "/tracking/frame/errors/max_abs")
    assert hand_t == result_t == [0, 500_000_000, 1_000_000_000]
