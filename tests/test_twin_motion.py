"""The twin's fast motion on a clock (``sim.motion = linearised``): the quasi-static path plus the
dynamics linearised about it, checked against the nonlinear Newmark integrator (the reference)
and the eigenfrequency; on the shipped sequences (slow) against the converged reference."""

from pathlib import Path

import numpy as np
import pytest

from metatwin.core.errors import ConfigError
from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.dynamics import Damping
from metatwin.twin.dynamics_corot import first_frequency_hz, flat_damping, integrate
from metatwin.twin.dynamics_linearised import LINEAR_DT_MS, LinearisedMotion
from metatwin.twin.mechanics import SimSpec
from metatwin.twin.statics import corot_solver
from metatwin.twin.statics.solver import TangentCache

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def row3_step():
    """The 1x8 beams without gravity, row 3 stepped from 0 to 1e-3 mA (the linear regime): the
    model, the currents, the rest state, the equilibrium under the step and its cache."""
    red = corot_solver.build_corot(get_sample("1x8-beams"), FieldSpec(), gravity=False)
    cur = np.array([1e-3 if b.name.startswith("row3") else 0.0 for b in red.sample.beams])
    q0 = corot_solver.solve_static(red, np.zeros_like(cur)).q
    cache = TangentCache()
    q1 = corot_solver.solve_static(red, cur, q0, cache=cache).q
    return red, cur, q0, q1, cache


def test_a_small_step_oscillates_at_the_first_eigenfrequency_undamped(row3_step):
    """Without damping the deviation after a small step swings at the tangent's first mode (an
    independent shift-invert Lanczos solve, with the lumped mass) within 1%."""
    red, cur, q0, q1, cache = row3_step
    motion = LinearisedMotion(red, q0, damping=Damping(zeta=0.0), dt_ms=0.5)
    motion.switch(cur, q1, cache)
    k = red.sample.node_names.index("n3_0")
    dof = red.node_dof[k, 2]
    x = []
    for _ in range(200):  # 100 ms
        motion.advance(0.5)
        x.append(motion.q[dof] - q1[dof])
    x = np.array(x)
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    assert len(up) >= 2
    t_up = 0.5 * (up + 1 + (-x[up] / (x[up + 1] - x[up])))
    f = 1e3 / float(np.mean(np.diff(t_up)))
    asm = corot_solver.Assembler(red, corot_solver.element_loads(red, cur))
    _, _, k1 = asm.terms(q1)
    assert f == pytest.approx(first_frequency_hz(asm, k1, motion.mass), rel=0.01)


def test_a_small_step_follows_the_nonlinear_integrator(row3_step):
    """In the linear regime the linearised motion is the Newmark integrator's motion (0.21 ms
    steps, Newton at every step), damping included: within 0.5% of the step's amplitude over
    34 ms (a period of the 1x8's first mode, 31 Hz) at 1.05 ms steps, and within 5% at the
    default 4.2 ms (TR-BDF2's error, second order in the step: that mode turns 0.8 rad a step)."""
    red, cur, q0, q1, cache = row3_step
    mass, alpha, beta = flat_damping(red)
    ref, _, _ = integrate(red, cur, q0, mass, alpha, beta, 0.21, 160, 1e-9)
    nodes = red.node_dof[:, 2]
    amp = float(np.abs(q1[nodes] - q0[nodes]).max())
    assert amp > 1e-4
    for dt, tol in ((1.05, 0.005), (LINEAR_DT_MS, 0.05)):
        motion = LinearisedMotion(red, q0, dt_ms=dt)
        motion.switch(cur, q1, cache)
        ours = []
        for _ in range(8):
            motion.advance(4.2)
            ours.append(motion.q[nodes] - q0[nodes])
        assert np.abs(np.array(ours) - ref[20::20]).max() < tol * amp


def test_the_default_clock_carries_the_translations_over_a_switch_and_comes_to_rest():
    """``apply_timed`` on the default motion: at a switch the translations and their velocities
    carry on, the deviation's rotations are the ones that balance its translations in the linear
    model (its rotation rows of K d vanish), the anchor is the settled equilibrium; held, the
    motion comes to rest there."""
    from metatwin.twin.backend import open_twin

    with open_twin(get_sample("2x2-nonlinear")) as twin:
        assert twin.sim.motion == "linearised"
        twin.apply_timed(np.array([0.3, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]))
        twin.advance(10.0)
        motion = twin._motion
        assert isinstance(motion, LinearisedMotion)
        q_before, v_before = motion.q.copy(), motion.v.copy()
        twin.apply_timed(np.array([0.2, 0.1, 0.1, 0.2, 0.1, 0.0, 0.0, 0.0]))
        assert twin.last.settled_by == "path" and motion.nonlinear_switches == 0
        moving = motion.mass > 0
        assert np.abs(motion.q - q_before)[moving].max() < 1e-12
        assert np.abs(motion.v - v_before)[moving].max() < 1e-12
        d = motion.q - motion.anchor
        assert np.abs(d[moving]).max() > 0.1  # (the anchor has moved)
        assert np.abs(motion._k @ d)[~moving].max() < 1e-9 * np.abs(motion._k @ d).max()
        assert np.array_equal(motion.anchor, twin._q)
        twin.advance(5.0)
        assert np.abs(twin.node_dz_mm() - twin.static_dz_mm()).max() > 1e-3  # on its way ...
        twin.advance(400.0)
        assert np.abs(twin.node_dz_mm() - twin.static_dz_mm()).max() < 1e-4  # ... and there


def test_after_a_snap_through_the_frame_is_the_nonlinear_integrator_s():
    """A switch whose settle snaps through (the 2x2's slack legs): until the next switch the
    motion is the Newmark integrator's, step for step (as ``integrate`` from rest gives it)."""
    from metatwin.twin.backend import open_twin

    with open_twin(get_sample("2x2-nonlinear")) as twin:
        twin.apply(np.array([0.3, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]))
        q0 = twin._q.copy()
        v = np.array([0.0, 0.3, 0.3, 0.0, 0.2, 0.0, 0.0, 0.0])
        twin.apply_timed(v)
        assert twin.last.settled_by != "path"
        motion = twin._motion
        assert motion.nonlinear_switches == 1
        ref, _, _ = integrate(twin.reduced, twin.network.current_matrix @ v, q0, motion.mass, motion.alpha,
                              motion.beta, 0.5, 12, 1e-7)
        nodes = twin.reduced.node_dof[:, 2]
        seen = []
        for _ in range(3):
            twin.advance(2.0)
            seen.append(motion.q[nodes] - q0[nodes])
        assert np.allclose(np.array(seen), ref[4::4], atol=1e-9)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("motion", "modal", "sim.motion must be 'linearised' or 'newmark'"),
    ("linear_dt_ms", 0.0, "sim.linear_dt_ms must be in"),
    ("linear_dt_ms", float("nan"), "sim.linear_dt_ms must be in"),
])
def test_bad_motion_settings_are_one_line_errors(key, value, message):
    with pytest.raises(ConfigError, match=message):
        SimSpec(**{key: value})


# --- the shipped sequences against the converged reference (slow) --------------------------------

SEQUENCES = [  # scenario, sample, first frame, frames: windows where the shapes move most
    ("4x4_morph_sequence.toml", "4x4", 20, 6),
    ("4x4_droplet_impact.toml", "4x4", 6, 6),
    ("1x8_droplet_drip.toml", "1x8-beams", 72, 8),
]


@pytest.mark.slow  # minutes each: the plan and the Newmark reference at 0.25, 0.125 ms (and finer)
@pytest.mark.parametrize(("scenario", "sample", "first", "frames"), SEQUENCES)
def test_the_linearised_motion_follows_the_converged_reference_on_the_shipped_sequences(
        scenario, sample, first, frames):
    """A window of each shipped sequence (planned as a run plans it), played from rest under its
    first frame's volts: the linearised motion stays within 5% of the largest displacement of the
    converged Newmark motion (time step halved from 0.25 ms until two halvings agree within 0.5%)."""
    from metatwin.control.bench_sequence import converged_reference, play_schedule, sequence_schedule

    volts = sequence_schedule(ROOT / "scenarios" / scenario)[first:first + frames]
    ours = play_schedule(sample, volts).dz_mm
    reference, dt = converged_reference(sample, volts)
    scale = float(np.abs(reference).max())
    error = float(np.abs(ours - reference).max()) / scale
    print(f"{scenario} frames {first}-{first + frames - 1}: {100 * error:.2f}% of {scale:.3f} mm (reference {dt} ms)")
    assert scale > 0.1
    assert error < 0.05


@pytest.mark.slow  # ~15 min: the 8x8's plan and its Newmark reference at 0.5 and 0.25 ms
def test_the_linearised_motion_follows_the_reference_on_the_8x8_morph():
    """Three frames of the 8x8 morph (around its largest volt change in its first second) against
    the converged Newmark motion (from 0.5 ms: the 8x8's 0.125 ms run alone takes ~10 min)."""
    from metatwin.control.bench_sequence import converged_reference, play_schedule, sequence_schedule

    volts = sequence_schedule(ROOT / "scenarios" / "8x8_morph_sequence.toml", 1.0)
    k = int(np.argmax(np.abs(np.diff(volts, axis=0)).max(axis=1)))
    window = volts[max(k - 1, 0):max(k - 1, 0) + 3]
    ours = play_schedule("8x8", window).dz_mm
    reference, dt = converged_reference("8x8", window, start_ms=0.5)
    scale = float(np.abs(reference).max())
    error = float(np.abs(ours - reference).max()) / scale
    print(f"8x8 morph frames {k - 1}-{k + 1}: {100 * error:.2f}% of {scale:.3f} mm (reference {dt} ms)")
    assert error < 0.05
