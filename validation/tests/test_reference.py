"""The twin's two models (the default corotational one, and the superelements) against the fine
MuJoCo reference (``validation/reference.py``).

The reference results are data (``validation/data/fine_reference*.json``), made by
``python -m validation.reference --out validation/data/fine_reference.json`` (single beams) and
``python -m validation.reference --what mesh --ds 0.1 --out validation/data/fine_reference_2x2.json`` and
``python -m validation.reference --what paths --ds 0.1 --out validation/data/fine_paths_2x2.json`` (the
load-path check; its taut-drive entries with ``--target 2,2,0,0,0,0,2,2 --via-index 5`` and ``2``
``--ramp-steps 1``, merged into the same file's ``paths`` list); the slow tests re-run parts of
that script and check the data and the reference's own consistency.

What holds, and what does not (README, "Where they disagree"): in the small-signal range the
superelement model matches the finest reference within a few %; at large deflection (≥ 5 mA on
one beam) it is much too stiff, while the corotational model follows the fine beam and comes
within 5% of the fine 2x2 mesh on its three cases (3.6-4.9%; 4.7% and 5.7% at the load-path
checks' two random drives). The 5% fidelity criteria that do not hold are kept as strict xfails,
so that the day a model meets them the suite says so. Those misses are against this data, the time-stepped
rods at ds 0.1 mm (4% stiff on the 2x2; made from rods built without ``straighten_slight_bends``); against the
mesh-converged static rods, on stable load paths, the corotational 2x2 is within 1% on all three cases
(0.21-0.61%) and at all nine ends of the load-path checks (0.13-0.87%) (validation/tests/test_reference_static.py).
"""

import functools
import itertools
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics.solver import build_reduced, solve_static
from validation.fidelity import fast_beam, fast_mesh
from validation.reference import FineModel, FineSettings, beam_currents_for

DATA = Path(__file__).resolve().parent.parent / "data"


def _beam_data() -> dict[float, dict[float, float]]:
    data = json.loads((DATA / "fine_reference.json").read_text())
    return {entry["settings"]["ds_mm"]: {c["current_ma"]: c["node_dz_mm"] for c in entry["cases"]}
            for entry in data["single_beam"]}


def test_mesh_reference_is_converged_and_its_gravity_sag_matches_the_fast_model():
    data = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    assert all(c["converged"] for c in data["cases"])
    s = get_sample(data["sample"])
    red = build_reduced(s, FieldSpec())
    sag = solve_static(red, np.zeros(len(s.beams))).q[red.node_dof[:, 2]]
    assert sag == pytest.approx(np.array(data["base_z_mm"]), rel=0.03)  # -0.377 vs -0.367 mm


def test_reference_data_is_converged_and_refines_monotonically():
    data = json.loads((DATA / "fine_reference.json").read_text())
    for entry in data["single_beam"]:
        assert all(c["converged"] for c in entry["cases"])
        z = [c["node_dz_mm"] for c in entry["cases"]]
        assert all(b > a > 0 for a, b in itertools.pairwise(z))  # more current, more lift


def test_superelement_model_matches_the_fine_reference_in_the_small_signal_range():
    ref = _beam_data()
    finest = ref[min(ref)]
    fast = fast_beam([0.05])
    assert fast[0.05] == pytest.approx(finest[0.05], rel=0.05)


@pytest.mark.xfail(strict=True, reason="known gap: the superelement model is too stiff at large deflection (README)")
def test_superelement_model_within_5_percent_of_the_fine_reference_on_one_beam_up_to_27_5_mA():
    ref = _beam_data()
    finest = ref[min(ref)]
    fast = fast_beam(sorted(finest))
    for i, z in finest.items():
        assert fast[i] == pytest.approx(z, rel=0.05), f"{i} mA"


@pytest.mark.xfail(strict=True, reason="known gap: the superelement model is too stiff at large deflection (README)")
def test_superelement_model_within_5_percent_of_the_fine_reference_on_the_2x2_mesh():
    data = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    fast = fast_mesh(data["sample"], [c["volts"] for c in data["cases"]])
    for case, f in zip(data["cases"], fast, strict=True):
        fine = np.array(case["node_dz_mm"])
        assert np.abs(f - fine).max() <= 0.05 * np.abs(fine).max(), case["volts"]


@pytest.mark.slow
def test_fine_reference_reproduces_its_data_and_does_not_depend_on_the_timestep():
    s = get_sample("1x8-beams")
    ref = _beam_data()[0.1]
    out = []
    for dt in (0.1, 0.05):
        fine = FineModel(s, FieldSpec(), FineSettings(ds_mm=0.1, timestep_ms=dt, gravity=False, max_steps=150_000),
                         only_chains=("row3",))
        k = fine.nodes.index(s.node_names.index("n3_0"))
        fine.settle(beam_currents_for(s, "row3", 0.05))
        r = fine.settle(beam_currents_for(s, "row3", 0.5))
        assert r.converged
        out.append(float(r.node_z_mm[k]))
    assert out[0] == pytest.approx(ref[0.5], rel=0.005)
    assert out[1] == pytest.approx(out[0], rel=0.01)


def test_corotational_model_within_5_percent_of_the_fine_reference_on_one_beam_flat_or_warm():
    """The corotational model (sim.model=corot) against the fine MuJoCo rods at both of their
    resolutions: the fine model is not mesh-converged itself (ds 0.1 vs 0.05 mm differ by up to
    13%), so the criterion is 5% of the range the two resolutions span."""
    from metatwin.twin.statics.corot_solver import PIECE_MM

    ref = _beam_data()
    currents = sorted(ref[min(ref)])
    flat = fast_beam(currents, piece_mm=PIECE_MM)
    warm = fast_beam(currents, warm=True, piece_mm=PIECE_MM)  # one load path, each from the last
    for i in currents:
        fine = [r[i] for r in ref.values()]
        assert 0.95 * min(fine) <= flat[i] <= 1.05 * max(fine), f"{i} mA: {flat[i]} vs {fine}"
        assert warm[i] == pytest.approx(flat[i], rel=0.01), f"{i} mA: one equilibrium"
    assert flat[27.5] > 4 * fast_beam([27.5])[27.5]  # the superelements' 0.81 mm: 5x too stiff


@functools.cache
def _corot_mesh_errors() -> tuple[float, ...]:
    """Largest node difference of the corotational 2x2 from the fine one, per case, over the
    fine case's largest displacement."""
    from metatwin.twin.statics.corot_solver import PIECE_MM

    data = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    fast = fast_mesh(data["sample"], [c["volts"] for c in data["cases"]], piece_mm=PIECE_MM)
    return tuple(float(np.abs(f - np.array(c["node_dz_mm"])).max() / np.abs(c["node_dz_mm"]).max())
                 for c, f in zip(data["cases"], fast, strict=True))


def test_corotational_model_within_5_percent_of_the_fine_reference_on_the_2x2_mesh():
    """README: 4.9%, 3.6%, 3.6% of the fine case's largest displacement (the corotational model
    moving the more, as the fine rods do when refined); the superelements are ~3.5x too stiff on
    the same cases (the xfail above)."""
    assert max(_corot_mesh_errors()) <= 0.05


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the corotational 2x2 settles 1.2% apart along different load paths at "
                                       "2 V (README); so do the physics' rods: the quasi-static fine rods at ds "
                                       "0.025 mm end 1.2% apart there, the damped time-stepped ones 1.7% (below)")
def test_corotational_2x2_has_one_equilibrium_whatever_the_load_path():
    from validation.fidelity import path_spread

    data = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    assert path_spread(data["sample"], data["cases"][1]["volts"])["spread_over_max_u"] < 0.01



def _steps(fine: FineModel, current_ma: np.ndarray, n: int) -> np.ndarray:
    """``n`` time steps of the fine model under follower loads; its node heights (mm) after them."""
    for _ in range(n):
        fine.apply_forces(current_ma)
        mujoco.mj_step(fine.model, fine.data)
    return fine.node_z_mm()


def test_fine_model_snapshot_restores_the_whole_state_and_vertex_damping_slows_it():
    """``FineModel.snapshot``/``restore`` (the load-path check branches two paths from one
    state) give back the same motion; ``vertex_damping`` damps the vertices' translations."""
    s = get_sample("1x8-beams")
    cur = beam_currents_for(s, "row3", 5.0)
    speeds = {}
    for damping in (0.0, 0.5):
        fine = FineModel(s, FieldSpec(), FineSettings(ds_mm=0.5, gravity=False, vertex_damping=damping),
                         only_chains=("row3",))
        z50 = _steps(fine, cur, 50)
        speeds[damping] = float(np.abs(fine.data.qvel).max())
        snap = fine.snapshot()
        first = _steps(fine, cur, 50)
        assert np.abs(first - z50).max() > 1e-5  # still moving
        fine.restore(snap)
        assert np.array_equal(fine.node_z_mm(), z50)
        assert np.array_equal(_steps(fine, cur, 50), first)
    assert speeds[0.5] < 0.5 * speeds[0.0]



def _paths_data() -> list[dict]:
    """The stored path checks: W0 = S0 = 3 V via random drive 2 (slack segments), then the taut
    W0 = W1 = N0 = N1 = 2 V via random drives 5 and 2 (one step, ``--ramp-steps 1``)."""
    return json.loads((DATA / "fine_paths_2x2.json").read_text())["paths"]


def _ends(ref: dict, model: str) -> dict[str, np.ndarray]:
    keys = ("via_ramp", "via_step", "direct")
    return {k: np.array(ref[f"fine_{k}_dz_mm"] if model == "fine" else ref[f"corot_{k}"]) for k in keys}


def test_damped_fine_2x2_ends_in_one_state_along_a_slow_ramp_a_step_and_a_start_from_rest():
    """The load-path check (``python -m validation.reference --what paths``, data in
    ``validation/data/fine_paths_2x2.json``) at W0 = S0 = 3 V, where segments are slack: the damped
    fine MuJoCo rods end within 1% of the largest displacement after a slow ramp from a random
    drive, a step from it and a step from rest, and every settle met the reference's criterion."""
    ref = _paths_data()[0]
    assert ref["target_volts"] == [3.0, 0, 0, 0, 3.0, 0, 0, 0] and ref["ramp_steps"] == 8
    fine = np.array(list(_ends(ref, "fine").values()))
    assert float(np.ptp(fine, axis=0).max()) < 0.01 * float(np.abs(fine).max())


def test_damped_fine_2x2_at_the_taut_drive_ends_more_than_1_percent_apart_along_two_load_paths():
    """The same check where every segment is taut (the drive of the corotational model's 1.2%
    path-spread xfail): from rest, and in one step from random drives 5 and 2, the damped fine
    rods end 0.5% and 1.7% of the largest displacement from the state from rest, and settled on
    once more each end stays put: the physics is not "one equilibrium within 1%" here either."""
    taut = _paths_data()[1:]
    assert [r["via_index"] for r in taut] == [5, 2]
    off = []
    for ref in taut:
        assert ref["target_volts"] == [2.0, 2.0, 0, 0, 0, 0, 2.0, 2.0] and ref["via_step_settled_on"]["converged"]
        fine = _ends(ref, "fine")
        scale = float(np.abs(fine["direct"]).max())
        off.append(float(np.abs(fine["via_step"] - fine["direct"]).max()) / scale)
        moved = np.array(ref["via_step_settled_on"]["node_z_mm"]) - np.array(ref["via_step"]["node_z_mm"])
        assert float(np.abs(moved).max()) < 0.001 * scale  # an equilibrium, not an unfinished settle
    assert off[0] < 0.01 < off[1]


def test_stored_corotational_path_answers_are_the_code_s():
    """Every settle of every stored path check met the reference's criterion, and the
    corotational model's answers along the same paths are the ones in the data (the model has not
    changed since they were made)."""
    from validation.fidelity import PathSpec, corot_paths

    for ref in _paths_data():
        assert all(ref[k]["converged"] for k in ("via", "via_ramp", "via_step", "direct"))
        spec = PathSpec(ref["sample"], tuple(ref["target_volts"]), ref["via_seed"], ref["via_index"],
                        ref["ramp_steps"])
        for k, v in corot_paths(spec).items():
            np.testing.assert_allclose(v, ref[f"corot_{k}"], atol=1e-6)


@pytest.mark.xfail(strict=True, reason="known gap: the corotational 2x2 ends 7.4% from the damped fine rods "
                                       "from the 0 V state and 19% via the random drive at W0 = S0 = 3 V, and 5.3% "
                                       "via random drive 2 at the taut 2 V drive (README, Load-path dependence)")
def test_corotational_2x2_ends_where_the_damped_fine_rods_do_along_every_load_path():
    """The 5% tolerance, on the paths of the load-path checks: the corotational model's warm settles
    against the damped fine rods at each path's end."""
    for ref in _paths_data():
        fine, corot = _ends(ref, "fine"), _ends(ref, "corot")
        for k in fine:
            assert float(np.abs(corot[k] - fine[k]).max()) <= 0.05 * float(np.abs(fine[k]).max()), k


def _via_errors() -> dict[int, float]:
    """Per random via drive of the load-path checks (settled from the 0 V state by both models):
    the corotational model's largest node difference from the fine rods, over the fine rods'
    largest displacement (the fine data hold heights from flat: their 0 V state is taken off)."""
    out = {}
    for ref in _paths_data():
        zero = np.array(ref["direct"]["node_z_mm"]) - np.array(ref["fine_direct_dz_mm"])
        fine = np.array(ref["via"]["node_z_mm"]) - zero
        out[ref["via_index"]] = float(np.abs(np.array(ref["corot_via"]) - fine).max() / np.abs(fine).max())
    return out


def test_corotational_2x2_at_the_random_via_drives_moves_more_than_the_fine_rods_within_6_percent():
    """README: 4.7% at random drive 2 and 5.7% at random drive 5, the corotational model moving
    the more at every node, as the fine rods do when refined (ds 0.1 mm is 7-12% stiff on the
    beam in the stiffening range)."""
    errs = _via_errors()
    assert sorted(errs) == [2, 5] and max(errs.values()) < 0.06
    for ref in _paths_data():
        zero = np.array(ref["direct"]["node_z_mm"]) - np.array(ref["fine_direct_dz_mm"])
        fine, corot = np.array(ref["via"]["node_z_mm"]) - zero, np.array(ref["corot_via"])
        assert np.all(np.abs(corot) > np.abs(fine))


@pytest.mark.xfail(strict=True, reason="known gap: at random drive 5 of the load-path checks the corotational "
                                       "2x2 is 5.7% from the fine rods (README, The 2x2 mesh)")
def test_corotational_2x2_within_5_percent_of_the_fine_rods_at_the_random_via_drives():
    assert max(_via_errors().values()) <= 0.05


def test_fine_2x2_has_a_second_stable_state_where_segments_are_slack():
    """``python -m validation.reference --what zero-step`` (data in ``validation/data/fine_paths_2x2.json``):
    the reference's own undamped step from the 0 V state to W0 = S0 = 3 V ends in a state that
    stays put when the rods are then damped and settled on (an equilibrium, not an unfinished
    settle), and that is more than 5% of the largest displacement from the state the damped
    paths all reach: the physics has several stable states on this drive. The same undamped step
    taken from rest ends in the damped paths' state, and stays there when damped."""
    data = json.loads((DATA / "fine_paths_2x2.json").read_text())
    zero, paths = data["zero_step"][0], _paths_data()[0]
    assert zero["target_volts"] == paths["target_volts"]
    assert all(zero[k]["converged"] for k in ("zero_volts", "step", "then_damped"))
    step, damped = np.array(zero["step"]["node_z_mm"]), np.array(zero["then_damped"]["node_z_mm"])
    base = np.array(zero["zero_volts"]["node_z_mm"])
    scale = float(np.abs(np.array(paths["fine_direct_dz_mm"])).max())
    assert float(np.abs(damped - step).max()) < 0.002 * scale
    other = np.array(paths["direct"]["node_z_mm"])
    assert float(np.abs(damped - other).max()) > 0.05 * scale
    np.testing.assert_allclose(base, -0.367, atol=0.005)  # the mesh reference's 0 V state
    # the same undamped step from rest (not from the sagged 0 V state) ends in the first state
    assert zero["from_rest"]["converged"] and zero["from_rest_then_damped"]["converged"]
    rest, rest_damped = np.array(zero["from_rest"]["node_z_mm"]), np.array(zero["from_rest_then_damped"]["node_z_mm"])
    assert float(np.abs(rest_damped - rest).max()) < 0.002 * scale
    assert float(np.abs(rest - other).max()) < 0.01 * scale


def test_reference_cli_refuses_a_malformed_target_before_running_anything(capsys):
    from validation.reference import main

    with pytest.raises(SystemExit) as exc:
        main(["--what", "paths", "--target", "2,2,x", "--out", "/nonexistent/never.json"])
    assert exc.value.code == 2
    assert "expected comma-separated finite port volts, got '2,2,x'" in capsys.readouterr().err
    for bad in (["--target", "2,nan,2"], ["--via-index", "-1"]):
        with pytest.raises(SystemExit):
            main(["--what", "paths", *bad, "--out", "/nonexistent/never.json"])
        assert f"got '{bad[1]}'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--what", "paths", "--target", "2,2,2", "--out", "/nonexistent/never.json"])
    assert "--target: expected 8 port volts (the 2x2-nonlinear's ports), got 3" in capsys.readouterr().err
