"""The fine reference's static solver (``twin/reference_static.py``): Newton on MuJoCo's own rod
forces. Its tangent is held to dense finite differences (every coupling inside the pattern), its
answers to zero residual, stability and path independence, and the stored refinement study
(``tests/data/fine_static.json``, made by ``python -m twin.reference_static --out ...``) to the
twin issue's "mesh refinement changes the fine serpentine result by < 2% at the default
resolution" and the fast model's 5%.
"""

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from twin.actuation.field import FieldSpec
from twin.fidelity import beam_currents_for
from twin.reference import FineModel, FineSettings
from twin.reference_static import DEFAULT_DS_MM, FD_STEP, FineStatics
from twin.samples import get_sample

DATA = Path(__file__).parent / "data"


def _joint_names(st: FineStatics) -> list[str]:
    m = st.fine.model
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or "" for j in range(m.njnt)]


def test_the_coloured_tangent_equals_dense_finite_differences():
    """On a coarse 2x2 (rows, columns turned in their frames, crossings tied, one beam cut: rods
    with a free end) at a deformed state with tension in the edges: the 40-evaluation tangent holds
    every coupling that the dense central differences (one column per coordinate) find."""
    st = FineStatics(FineModel(get_sample("2x2-nonlinear"), FieldSpec(), FineSettings(ds_mm=0.5, mass_scale=1.0),
                               cut=("row0.1",)))
    assert any(name.endswith("_twist") for name in _joint_names(st))
    rng = np.random.default_rng(1)
    q = st.q_rest + rng.normal(0.0, 0.02, len(st.q_rest))
    mu = rng.normal(0.0, 1e-3, st.ne)
    cur = rng.uniform(-10, 10, len(st.fine.sample.beams))
    a, _ = st.tangent(q, mu, cur)
    dense = np.zeros((len(q), len(q)))
    for j in range(len(q)):
        qp, qm = q.copy(), q.copy()
        qp[j] += FD_STEP
        qm[j] -= FD_STEP
        dense[:, j] = -(st.residual(qp, mu, cur)[0] - st.residual(qm, mu, cur)[0]) / (2 * FD_STEP)
    scale = np.abs(dense).max()
    assert np.abs(a.toarray() - dense).max() < 1e-9 * scale
    assert np.abs(dense).max() > 0 and a.nnz < 0.05 * dense.size  # local: a few % of the entries


def test_static_equilibrium_is_stable_exact_and_path_independent_on_a_beam():
    """One beam at a coarse resolution: from the rest shape and via 0.5 mA the same stable state,
    forces balanced and edges at their length."""
    settings = FineSettings(ds_mm=0.4, gravity=False, mass_scale=1.0)
    st = FineStatics(FineModel(get_sample("1x8-beams"), FieldSpec(), settings, only_chains=("row3",)))
    s = st.fine.sample
    cur = beam_currents_for(s, "row3", 2.0)
    flat = st.solve(cur)
    via = st.solve(cur, start=st.solve(beam_currents_for(s, "row3", 0.5)))
    assert flat.converged and via.converged
    assert flat.negative_eigenvalues == 0
    r, c = st.residual(flat.q, flat.mu, cur)
    assert np.abs(r).max() < 1e-9 and np.abs(c).max() < 1e-10
    assert np.abs(flat.node_z_mm - via.node_z_mm).max() < 1e-7
    assert flat.node_z_mm.max() > 0.1


def _static_beam() -> dict[float, dict[float, float]]:
    data = json.loads((DATA / "fine_static.json").read_text())
    for entry in data["single_beam"]:
        assert all(c["converged"] and c["negative_eigenvalues"] == 0 for c in entry["cases"]), entry["ds_mm"]
    return {e["ds_mm"]: {c["current_ma"]: c["node_dz_mm"] for c in e["cases"]} for e in data["single_beam"]}


def test_the_fine_beam_refines_by_less_than_2_percent_at_the_default_resolution():
    """The twin issue's "mesh refinement changes the fine serpentine result by < 2% at the default
    resolution": the static solve at ds 0.025 mm against 0.0125 mm, at every current (README:
    0.1-1.2%); and the refinement converges: each halving of ds changes the answer by less than
    0.6x the change of the one before, always in the same sense (the coarser rods are stiffer)."""
    ref = _static_beam()
    ds = sorted(ref, reverse=True)  # coarsest first
    assert ds[-2:] == [DEFAULT_DS_MM, DEFAULT_DS_MM / 2]
    for i in ref[ds[-1]]:
        z = [ref[d][i] for d in ds]
        steps = np.diff(z)
        assert np.all(steps > 0), f"{i} mA: {z}"
        assert np.all(steps[1:] < 0.6 * steps[:-1]), f"{i} mA: {z}"
        assert abs(z[-2] - z[-1]) < 0.02 * z[-1], f"{i} mA: {z}"


def test_the_corotational_beam_meets_the_converged_fine_rods():
    """Two independent discretisations meet: the corotational model with 0.175 mm pieces and
    MuJoCo's rods at ds 0.0125 mm within 0.5% at every current (0.15%); with the default 0.7 mm
    pieces within the issue's 5% (4.7% at 27.5 mA, README)."""
    from twin.fidelity import fast_beam
    from twin.statics.corot_solver import PIECE_MM

    ref = _static_beam()
    finest = ref[min(ref)]
    currents = sorted(finest)
    for piece, tol in ((0.175, 0.005), (PIECE_MM, 0.05)):
        corot = fast_beam(currents, piece_mm=piece)
        for i in currents:
            assert corot[i] == pytest.approx(finest[i], rel=tol), f"{piece} mm pieces, {i} mA"


def test_the_time_stepped_reference_agrees_with_the_static_one_where_its_creep_is_fast():
    """The stored time-stepped beam (ds 0.1 mm, tests/data/fine_reference.json) against the static
    solve at the same ds: within 0.5% at 5 and 27.5 mA (0.13%, 0.06%); at 0.05 and 0.5 mA its
    extrapolated creep overshoots (2.3%, 3.9%; README)."""
    stepped = json.loads((DATA / "fine_reference.json").read_text())["single_beam"]
    dyn = {c["current_ma"]: c["node_dz_mm"] for e in stepped if e["settings"]["ds_mm"] == 0.1 for c in e["cases"]}
    static = _static_beam()[0.1]
    for i in (5.0, 27.5):
        assert dyn[i] == pytest.approx(static[i], rel=0.005), f"{i} mA"


@pytest.mark.slow
def test_the_static_reference_reproduces_its_data():
    """``beam_cases`` at ds 0.1 mm (~1 min) gives the stored answers."""
    from twin.reference_static import beam_cases

    again = {c["current_ma"]: c["node_dz_mm"] for c in beam_cases(0.1)["cases"]}  # type: ignore[union-attr]
    for i, z in _static_beam()[0.1].items():
        assert again[i] == pytest.approx(z, rel=1e-6), f"{i} mA"


def test_the_static_2x2_agrees_with_the_time_stepped_one_and_the_corotational_model():
    """The 2x2 mesh at ds 0.1 mm (gravity on, from the 0 V state): the static solve and the stored
    time-stepped settles (tests/data/fine_reference_2x2.json) within 1.5% of the case's largest
    displacement (0.9-1.0%), and the corotational model within the issue's 5% of the static
    answers (4.4%; README, The 2x2 mesh)."""
    from twin.fidelity import fast_mesh
    from twin.statics.corot_solver import PIECE_MM

    static = json.loads((DATA / "fine_static.json").read_text())["mesh"][0]
    stepped = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    assert static["ds_mm"] == stepped["settings"]["ds_mm"] == 0.1
    assert all(c["converged"] and c["negative_eigenvalues"] == 0 for c in static["cases"])
    by_volts = {tuple(c["volts"]): np.array(c["node_dz_mm"]) for c in stepped["cases"]}
    volts = [c["volts"] for c in static["cases"]]
    corot = fast_mesh(static["sample"], volts, piece_mm=PIECE_MM)
    for case, c in zip(static["cases"], corot, strict=True):
        z = np.array(case["node_dz_mm"])
        scale = np.abs(z).max()
        assert np.abs(by_volts[tuple(case["volts"])] - z).max() < 0.015 * scale, case["volts"]
        assert np.abs(c - z).max() < 0.05 * scale, case["volts"]


def _beam_statics(ds_mm: float) -> FineStatics:
    settings = FineSettings(ds_mm=ds_mm, gravity=False, mass_scale=1.0)
    return FineStatics(FineModel(get_sample("1x8-beams"), FieldSpec(), settings, only_chains=("row3",)))


def test_a_state_transferred_to_the_same_resolution_is_the_same_state():
    """``transfer`` between two models of one resolution gives back every coordinate (the
    edge rotations it interpolates reproduce the edges they came from), on a 2x2 with a cut beam
    (rods with a free end, whose last edge has a twist) sagging under its weight."""
    from twin.reference_static import transfer

    s = get_sample("2x2-nonlinear")
    make = lambda: FineStatics(FineModel(s, FieldSpec(), FineSettings(ds_mm=0.5, mass_scale=1.0),  # noqa: E731
                                         cut=("row0.1",)))
    a, b = make(), make()
    r = a.solve(np.zeros(len(s.beams)))
    assert r.converged and np.abs(r.q).max() > 0.1 and np.abs(r.q[a.dof_kind == 3]).max() > 1e-3
    assert np.abs(transfer(a, r.q, b) - r.q).max() < 1e-9


@pytest.mark.parametrize("current_ma", [0.5, 27.5])
def test_a_coarse_answer_refined_is_the_finer_rods_own_answer(current_ma):
    """Nested refinement: a beam's equilibrium at ds 0.4 mm carried onto the ds 0.2 mm rods and
    solved there (``solve_near``: relaxation, then a homotopy) is the equilibrium that the 0.2 mm
    rods reached along their own load path (the stored refinement study), at a small load, where
    the transferred state's errors outweigh the load, and in the stiffening range, where the two
    resolutions differ by ~20%."""
    from twin.reference_static import transfer

    coarse, fine = _beam_statics(0.4), _beam_statics(0.2)
    cur = beam_currents_for(fine.fine.sample, "row3", current_ma)
    near = fine.solve_near(transfer(coarse, coarse.solve(cur).q, fine), cur)
    assert near.converged and near.negative_eigenvalues == 0
    k = fine.fine.nodes.index(fine.fine.sample.node_names.index("n3_0"))
    assert near.node_z_mm[k] == pytest.approx(_static_beam()[0.2][current_ma], rel=1e-6)
    r, c = fine.residual(near.q, near.mu, cur)
    assert np.abs(r).max() < 1e-9 and np.abs(c).max() < 1e-10
