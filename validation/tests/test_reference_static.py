"""The fine reference's static solver (``validation/reference_static.py``): Newton on MuJoCo's own rod
forces. Its tangent is held to dense finite differences (every coupling inside the pattern), its
answers to zero residual, stability and path independence, and the stored refinement study
(``validation/data/fine_static.json``, made by ``python -m validation.reference_static --out ...``) to the
requirement "mesh refinement changes the fine serpentine result by < 2% at the default
resolution" and to the fast model's 5% tolerance.
"""

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from validation.fidelity import beam_currents_for
from validation.reference import FineModel, FineSettings
from validation.reference_static import DEFAULT_DS_MM, FD_STEP, FineStatics

DATA = Path(__file__).resolve().parent.parent / "data"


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


def test_the_unstable_modes_equal_the_dense_reduced_eigenproblem():
    """The saddle descent's modes (shift-invert Lanczos on the KKT matrix, shifted below the
    spectrum) against the dense eigenproblem on the constraints' null space (an orthonormal basis Z
    by SVD: ``Z'SZ x = lambda Z'DZ x``, S the tangent's symmetric part), on a coarse 2x2 at a
    deformed state (its sag under its weight, scaled by 1.05: edges stretched, four negative
    eigenvalues): the same negative eigenvalues, as many as the inertia counts, most negative
    first, and eigenvectors tangent to the constraints that satisfy the projected equation."""
    import scipy.linalg as sla

    st = FineStatics(FineModel(get_sample("2x2-nonlinear"), FieldSpec(), FineSettings(ds_mm=0.5, mass_scale=1.0)))
    cur = np.zeros(len(st.fine.sample.beams))
    sag = st.solve(cur)
    assert sag.negative_eigenvalues == 0
    q, mu = st.q_rest + 1.05 * (sag.q - st.q_rest), 1.05 * sag.mu
    vals, vecs = st.unstable_modes(q, mu, cur)
    a, jac = st.tangent(q, mu, cur)
    sym = 0.5 * (a + a.T).toarray()
    z = sla.null_space(jac.toarray())
    d = np.where(st.dof_kind < 3, 1.0, 0.01)
    dense = sla.eigh(z.T @ sym @ z, z.T @ (d[:, None] * z), eigvals_only=True)
    assert 2 <= len(vals) == np.count_nonzero(dense < 0) == st.negative_eigenvalues(q, mu, cur)
    assert np.allclose(vals, dense[: len(vals)], rtol=1e-8)
    assert np.all(np.diff(vals) > 0)
    assert np.abs(jac @ vecs).max() < 1e-10 * np.abs(vecs).max()
    assert np.abs(z.T @ (sym @ vecs - d[:, None] * vecs * vals)).max() < 1e-8 * np.abs(sym @ vecs).max()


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
    """The requirement "mesh refinement changes the fine serpentine result by < 2% at the default
    resolution": the static solve at ds 0.025 mm against 0.0125 mm, at every current (README:
    FIGURE), and the refinement converges: each halving of ds changes the answer by less than
    0.6x the change of the one before, always in the same sense (the coarser rods are stiffer)."""
    ref = _static_beam()
    ds = sorted(ref, reverse=True)  # coarsest first
    assert DEFAULT_DS_MM in ds and DEFAULT_DS_MM / 2 in ds
    for i in ref[ds[-1]]:
        z = [ref[d][i] for d in ds]
        steps = np.diff(z)
        assert np.all(steps > 0), f"{i} mA: {z}"
        assert np.all(steps[1:] < 0.6 * steps[:-1]), f"{i} mA: {z}"
        assert abs(ref[DEFAULT_DS_MM][i] - ref[DEFAULT_DS_MM / 2][i]) < 0.02 * ref[DEFAULT_DS_MM / 2][i], f"{i} mA: {z}"


def test_the_corotational_beam_meets_the_converged_fine_rods():
    """Two independent discretisations meet: the corotational model with 0.175 mm pieces and
    MuJoCo's rods at ds 0.0125 mm within 0.5% at every current (0.15%); with the default 0.7 mm
    pieces within the 5% tolerance (4.7% at 27.5 mA, README)."""
    from metatwin.twin.statics.corot_solver import PIECE_MM
    from validation.fidelity import fast_beam

    ref = _static_beam()
    finest = ref[min(ref)]
    currents = sorted(finest)
    for piece, tol in ((0.175, 0.005), (PIECE_MM, 0.05)):
        corot = fast_beam(currents, piece_mm=piece)
        for i in currents:
            assert corot[i] == pytest.approx(finest[i], rel=tol), f"{piece} mm pieces, {i} mA"


def test_the_time_stepped_reference_agrees_with_the_static_one_where_its_creep_is_fast():
    """The stored time-stepped beam (ds 0.1 mm, validation/data/fine_reference.json) against the static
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
    from validation.reference_static import beam_cases

    again = {c["current_ma"]: c["node_dz_mm"] for c in beam_cases((0.1,))[0]["cases"]}  # type: ignore[union-attr]
    for i, z in _static_beam()[0.1].items():
        assert again[i] == pytest.approx(z, rel=1e-6), f"{i} mA"


def test_the_static_2x2_agrees_with_the_time_stepped_one_and_the_corotational_model():
    """The 2x2 mesh at ds 0.1 mm (gravity on, from the 0 V state, the static paths on stable
    states): the static solve and the stored time-stepped settle
    (validation/data/fine_reference_2x2.json) within 1.5% of the case's largest displacement
    (0.96-1.22%), and the corotational model within the 5% tolerance of the static answer
    (3.7-4.3%; README, The 2x2 mesh)."""
    from metatwin.twin.statics.corot_solver import PIECE_MM
    from validation.fidelity import fast_mesh

    static = _static_mesh("cases")[0.1]
    stepped = json.loads((DATA / "fine_reference_2x2.json").read_text())["mesh"][0]
    assert static["ds_mm"] == stepped["settings"]["ds_mm"] == 0.1
    cases = static["cases"]
    assert len(cases) == 3 and all(c["converged"] and c["negative_eigenvalues"] == 0 for c in cases)
    by_volts = {tuple(c["volts"]): np.array(c["node_dz_mm"]) for c in stepped["cases"]}
    corot = fast_mesh(static["sample"], [c["volts"] for c in cases], piece_mm=PIECE_MM)
    for case, c in zip(cases, corot, strict=True):
        z = np.array(case["node_dz_mm"])
        scale = np.abs(z).max()
        assert np.abs(by_volts[tuple(case["volts"])] - z).max() < 0.015 * scale, case["volts"]
        assert np.abs(c - z).max() < 0.05 * scale, case["volts"]


@pytest.mark.slow
def test_a_saddle_of_the_2x2_descends_to_the_stable_state_of_the_load_path():
    """The taut 2 V drive's stable state on the ds 0.2 mm rods' path (no descent needed there),
    refined onto ds 0.1 mm, lands next to a saddle of those rods (negative eigenvalues); from it
    ``stabilise`` descends to a stable equilibrium (forces balanced to 1e-9 mN, edges at their
    length), within 1% of the one the ds 0.1 mm rods' own path reaches by leaving its unstable
    branch (stored; 0.3%). ~4 min."""
    from metatwin.core.network import build_network
    from validation.reference_static import transfer

    s = get_sample("2x2-nonlinear")
    coarse, fine = (FineStatics(FineModel(s, FieldSpec(), FineSettings(ds_mm=ds, mass_scale=1.0))) for ds in (0.2, 0.1))
    volts = (2.0, 2.0, 0, 0, 0, 0, 2.0, 2.0)
    cur = build_network(s).current_matrix @ np.asarray(volts)
    path = coarse.solve(cur, start=coarse.solve(np.zeros(len(s.beams))))
    assert path.converged and path.negative_eigenvalues == 0 and path.descents == 0
    near = fine.solve_near(transfer(coarse, path.q, fine), cur)
    assert near.negative_eigenvalues > 0
    out = fine.stabilise(near)
    assert out.negative_eigenvalues == 0 and out.converged and out.descents >= 1
    r, c = fine.residual(out.q, out.mu, cur)
    assert np.abs(r).max() < 1e-9 and np.abs(c).max() < 1e-10
    stored = _static_mesh("cases")[0.1]
    case = next(c for c in stored["cases"] if tuple(c["volts"]) == volts)
    z = np.array(case["node_dz_mm"])
    assert case["descents"] >= 1 and case["negative_eigenvalues"] == 0
    assert np.abs(out.node_z_mm - np.array(stored["base_z_mm"]) - z).max() < 0.01 * np.abs(z).max()


def _beam_statics(ds_mm: float) -> FineStatics:
    settings = FineSettings(ds_mm=ds_mm, gravity=False, mass_scale=1.0)
    return FineStatics(FineModel(get_sample("1x8-beams"), FieldSpec(), settings, only_chains=("row3",)))


@pytest.mark.slow  # ~12 s: a 2x2 with a cut beam at ds 0.1 mm, solved twice
def test_a_state_transferred_to_the_same_resolution_is_the_same_state():
    """``transfer`` between two models of one resolution gives back every coordinate (the
    edge rotations it interpolates reproduce the edges they came from), on a 2x2 with a cut beam
    (rods with a free end, whose last edge has a twist) sagging under its weight."""
    from validation.reference_static import transfer

    s = get_sample("2x2-nonlinear")
    make = lambda: FineStatics(FineModel(s, FieldSpec(), FineSettings(ds_mm=0.5, mass_scale=1.0),  # noqa: E731
                                         cut=("row0.1",)))
    a, b = make(), make()
    r = a.solve(np.zeros(len(s.beams)))
    assert r.converged and np.abs(r.q).max() > 0.1 and np.abs(r.q[a.dof_kind == 3]).max() > 1e-3
    assert np.abs(transfer(a, r.q, b) - r.q).max() < 1e-9


@pytest.mark.parametrize("current_ma", [0.5, pytest.param(27.5, marks=pytest.mark.slow)])
def test_a_coarse_answer_refined_is_the_finer_rods_own_answer(current_ma):
    """Nested refinement: a beam's equilibrium at ds 0.4 mm carried onto the ds 0.2 mm rods and
    solved there (``solve_near``: relaxation, then a homotopy) is the equilibrium that the 0.2 mm
    rods reached along their own load path (the stored refinement study), at a small load, where
    the transferred state's errors outweigh the load, and in the stiffening range, where the two
    resolutions differ by ~20%."""
    from validation.reference_static import transfer

    coarse, fine = _beam_statics(0.4), _beam_statics(0.2)
    cur = beam_currents_for(fine.fine.sample, "row3", current_ma)
    near = fine.solve_near(transfer(coarse, coarse.solve(cur).q, fine), cur)
    assert near.converged and near.negative_eigenvalues == 0
    k = fine.fine.nodes.index(fine.fine.sample.node_names.index("n3_0"))
    assert near.node_z_mm[k] == pytest.approx(_static_beam()[0.2][current_ma], rel=1e-6)
    r, c = fine.residual(near.q, near.mu, cur)
    assert np.abs(r).max() < 1e-9 and np.abs(c).max() < 1e-10


@pytest.mark.parametrize(("sample_name", "ds_mm", "chains"), [("2x2-nonlinear", 0.025, None),
                                                              ("1x8-beams", 0.0125, ("row3",))])
def test_the_fine_rods_rest_shape_is_at_rest_at_fine_resolutions(sample_name, ds_mm, chains):
    """Unloaded and weightless, the compiled rods feel no force in their rest shape. Without
    ``straighten_slight_bends`` they would at fine resolutions (1.8 mN at ds 0.025 mm on the 2x2,
    1.6 mN at 0.0125 mm on the beam, 10 mN at 0.0125 mm on the 2x2): the vertex where a straight
    piece begins just past an arc's end can be bent by less than MuJoCo's 1e-4 rad, which MuJoCo
    takes for straight (and the 24-chord arc polygon and the MJCF's 6 decimals add more such
    vertices)."""
    s = get_sample(sample_name)
    st = FineStatics(FineModel(s, FieldSpec(), FineSettings(ds_mm=ds_mm, mass_scale=1.0), only_chains=chains))
    r, c = st.residual(st.q_rest, np.zeros(st.ne), np.zeros(len(s.beams)), weight=0.0)
    assert np.abs(r).max() < 1e-6 and np.abs(c).max() < 1e-9


def test_slight_bends_are_straightened_and_nothing_else_moves():
    """``straighten_slight_bends`` on an arc (radius 0.3 mm) running into a straight, resampled so
    that the first point past the arc's end is bent by less than MuJoCo's threshold: afterwards no
    point is bent by less than it (but not at all), and the one point moved (the arc's last)
    moved by less than 0.1 um."""
    from metatwin.twin.models.device import STRAIGHT_BELOW_RAD, _bends, straighten_slight_bends

    r, ds = 0.3, 0.025
    a = 0.001  # mm of the first straight edge that lie on the arc: a bend of ~a^2 / (2 r ds) = 7e-5 rad
    phi = np.linspace(0.0, np.pi / 2, 2000)
    arc = np.c_[r * np.sin(phi), r * (1 - np.cos(phi))]
    dense = np.r_[arc, arc[-1] + np.c_[np.zeros(400), np.linspace(1e-3, 0.4, 400)]]
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    arc_end = np.pi / 2 * r
    at = np.r_[np.arange(arc_end - a, 0, -ds)[::-1], np.arange(arc_end - a + ds, s[-1], ds)]
    pts = np.c_[np.interp(at, s, dense[:, 0]), np.interp(at, s, dense[:, 1])]
    before = _bends(pts)
    assert np.any((before > 1e-12) & (before < STRAIGHT_BELOW_RAD))
    out = straighten_slight_bends(pts)
    after = _bends(out)
    assert not np.any((after > 1e-12) & (after < STRAIGHT_BELOW_RAD))
    moved = np.linalg.norm(out - pts, axis=1)
    assert np.count_nonzero(moved) == 1 and moved.max() < 1e-4


def _static_mesh(part: str) -> dict[float, dict]:
    """The stored static 2x2 entries (by ds) that hold ``part`` (``cases`` or ``paths``)."""
    return {e["ds_mm"]: e for e in json.loads((DATA / "fine_static.json").read_text())["mesh"] if part in e}


def test_the_fine_2x2_refines_by_less_than_2_percent_at_the_default_resolution():
    """The 2x2's three cases (paths from the 0 V state at ds 0.1 mm, refined to 0.0125 mm): every
    answer converged and stable, each halving of ds changes the node heights by less than 0.6x the
    change before, and ds 0.025 -> 0.0125 mm by less than 2% of the largest displacement (README:
    0.27-0.30%). The paths to the two symmetric drives each leave an unstable branch once (without
    that they end in saddles), the third does not need to; no refinement needs a descent."""
    mesh = _static_mesh("cases")
    ds = sorted(mesh, reverse=True)
    assert DEFAULT_DS_MM in ds and DEFAULT_DS_MM / 2 in ds
    for k in range(len(mesh[ds[0]]["cases"])):
        cases = [mesh[d]["cases"][k] for d in ds]
        assert all(c["converged"] and c["negative_eigenvalues"] == 0 for c in cases), cases[0]["volts"]
        assert all(c["descents"] == 0 for c in cases[1:]), cases[0]["volts"]  # refined on the same branch
        z = np.array([c["node_dz_mm"] for c in cases])
        changes = np.abs(np.diff(z, axis=0)).max(axis=1)
        assert np.all(changes[1:] < 0.6 * changes[:-1]), z
        i = ds.index(DEFAULT_DS_MM)
        assert np.abs(z[i] - z[i + 1]).max() < 0.02 * np.abs(z[-1]).max(), z
    assert [c["descents"] for c in mesh[ds[0]]["cases"]] == [1, 1, 0]


def test_the_corotational_2x2_is_within_1_percent_of_the_converged_fine_rods():
    """The 5% tolerance on the 2x2, against the mesh-converged fine rods (ds 0.0125 mm) in
    the stable states of their load paths: the corotational model (0.7 mm pieces) within
    0.21-0.61% of the largest displacement on all three cases (README); against the same rods at
    ds 0.1 mm it is 3.7-4.3% (their mesh error)."""
    from metatwin.twin.statics.corot_solver import PIECE_MM
    from validation.fidelity import fast_mesh

    mesh = _static_mesh("cases")
    finest = mesh[min(mesh)]["cases"]
    assert len(finest) == 3 and all(c["negative_eigenvalues"] == 0 for c in finest)
    corot = fast_mesh("2x2-nonlinear", [c["volts"] for c in finest], piece_mm=PIECE_MM)
    for case, c in zip(finest, corot, strict=True):
        z = np.array(case["node_dz_mm"])
        assert np.abs(c - z).max() < 0.01 * np.abs(z).max(), case["volts"]


def test_the_corotational_2x2_follows_the_converged_fine_rods_along_the_load_paths():
    """The load-path checks, statically (``--what paths``: quasi-static paths of the fine rods at
    ds 0.1 mm, refined to the default 0.025 mm): under each random via drive, and at each target
    reached from it and from the 0 V state, the corotational model's warm settles along the same
    paths end within 1% of the fine rods' largest displacement (0.13-0.87%), the slack drive's two
    ends 24% apart included (its path dependence is the physics'). Every fine end is a stable
    state (the path from the 0 V state to the taut drive leaves an unstable branch once)."""
    from validation.fidelity import PathSpec, corot_paths

    checks = _static_mesh("paths")[DEFAULT_DS_MM]["paths"]
    assert len(checks) == 3
    for check in checks:
        spec = PathSpec("2x2-nonlinear", tuple(check["target_volts"]), check["via_seed"], check["via_index"], 1)
        corot = corot_paths(spec)
        for key in ("via", "via_step", "direct"):
            end = check[key]
            assert end["converged"] and end["negative_eigenvalues"] == 0, (check["target_volts"], key)
            z = np.array(end["node_dz_mm"])
            assert np.abs(corot[key] - z).max() < 0.01 * np.abs(z).max(), (check["target_volts"], key)
