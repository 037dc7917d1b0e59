"""The corotational piece model (``metatwin.twin.statics.corot`` / ``pieces``) against independent references.

- rigid motions of every piece, however large, cost no strain energy;
- in the small-load limit it equals the linear condensation (linear elasticity);
- its Lorentz potential's virtual work equals that of the vertex forces ``I dl x B`` computed
  from the wire's current shape (follower loads; finite differences);
- the assembled gradient equals finite differences of the assembled energy, and the Hessian
  (written out for the loads, automatic for the frame) finite differences of the gradient;
- the mixed tangent is the exact Hessian when the stresses are the state's own;
- the path-following solve lands on the same equilibrium from flat and warm on one beam, and
  reaches the paper's deflections on the 4x4.
"""

import numpy as np
import pytest
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.actuation.lorentz import MA_MM_T_TO_MN
from metatwin.twin.pose import piece_displacements
from metatwin.twin.statics import corot
from metatwin.twin.statics.corot_solver import Assembler, build_corot, element_loads, solve_static
from validation.fidelity import beam_currents_for


@pytest.fixture(scope="module")
def beam_model():
    return build_corot(get_sample("1x8-beams"), FieldSpec(), gravity=False, piece_mm=1.0)


def _rigid_qe(red, rot: Rotation, shift: np.ndarray) -> np.ndarray:
    """End dofs of every piece under one rigid motion of the whole sample."""
    out = np.zeros((len(red.pieces.pieces), 12))
    phi = rot.as_rotvec()
    for h, pc in enumerate(red.pieces.pieces):
        for k, x in ((0, pc.points[0]), (6, pc.points[-1])):
            out[h, k : k + 3] = rot.apply(x) + shift - x
            out[h, k + 3 : k + 6] = phi
    return out


def test_large_rigid_motions_cost_no_strain_energy(beam_model):
    red = beam_model
    data = red.pieces.data(np.zeros(len(red.sample.beams)))  # no loads: energy = strain energy
    for angle in (0.3, 1.2, 2.5):
        rot = Rotation.from_rotvec(angle * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]))
        e = corot.energies(_rigid_qe(red, rot, np.array([0.4, -1.0, 2.0])), data)
        assert np.abs(e).max() < 1e-12


def test_small_load_limit_equals_the_linear_condensation(beam_model):
    red = beam_model
    s = red.sample
    k = s.node_names.index("n3_0")
    cur = beam_currents_for(s, "row3", 1.0)
    _, g, h = Assembler(red, red.pieces.data(cur)).terms(np.zeros(red.n_dof))
    linear = -spla.spsolve(h.tocsc(), g)[red.node_dof[k, 2]]  # K u = f of the condensed pieces
    tiny = 1e-4
    z = solve_static(red, cur * tiny).q[red.node_dof[k, 2]] / tiny
    assert z == pytest.approx(linear, rel=1e-4)
    assert linear == pytest.approx(0.755, rel=0.01)  # mm per mA, as the linear superelement condensation gives


def test_lorentz_potential_does_the_work_of_the_follower_forces_on_the_current_wire(beam_model):
    red = beam_model
    s = red.sample
    cur = beam_currents_for(s, "row3", 20.0)
    q = solve_static(red, cur).q  # a large deflection: legs tilted far out of plane
    data = red.pieces.data(cur)
    data["k"] = np.zeros_like(data["k"])  # the load potential alone
    asm = Assembler(red, data)
    rng = np.random.default_rng(1)
    dq = rng.normal(size=red.n_dof) * 1e-6
    dv = (asm.energy(q + dq) - asm.energy(q - dq)) / 2  # dV along dq

    work = 0.0
    zero = np.zeros(len(s.beams))
    plus, minus = piece_displacements(red, q + dq, zero), piece_displacements(red, q - dq, zero)
    here = piece_displacements(red, q, zero)
    for h, pc in enumerate(red.pieces.pieces):
        x = pc.points + here[h]
        dx = (plus[h] - minus[h]) / 2
        bvec = red.pieces.per_ma["b"][h] / MA_MM_T_TO_MN  # the (uniform) field, T
        edge_f = MA_MM_T_TO_MN * cur[pc.beam] * np.cross(np.diff(x, axis=0), bvec)
        f = np.zeros_like(x)
        f[:-1] += 0.5 * edge_f
        f[1:] += 0.5 * edge_f
        work += float(np.sum(f * dx))
    assert dv == pytest.approx(-work, rel=1e-4, abs=1e-15)


def test_assembled_gradient_matches_finite_differences():
    s = get_sample("2x2-nonlinear")
    red = build_corot(s, FieldSpec(), piece_mm=2.0, cut=("row0.1",))
    rng = np.random.default_rng(0)
    asm = Assembler(red, red.pieces.data(rng.uniform(-10, 10, len(s.beams))))
    q = rng.normal(size=red.n_dof) * 0.05
    g = asm.gradient(q)
    for j in rng.choice(red.n_dof, 8, replace=False):
        e = np.zeros(red.n_dof)
        e[j] = 1e-6
        fd = (asm.energy(q + e) - asm.energy(q - e)) / 2e-6
        assert g[j] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_hessian_matches_finite_differences_of_the_gradient_and_the_mixed_tangent_reduces_to_it():
    s = get_sample("2x2-nonlinear")
    red = build_corot(s, FieldSpec(), piece_mm=2.0)
    rng = np.random.default_rng(2)
    data = red.pieces.data(rng.uniform(-20, 20, len(s.beams)))
    qe = rng.normal(size=(len(red.pieces.pieces), 12)) * 0.2  # rotations of ~0.2 rad
    _, g, h = corot.terms(qe, data)
    dqe = rng.normal(size=qe.shape)
    fd = (corot.gradients(qe + 1e-6 * dqe, data) - corot.gradients(qe - 1e-6 * dqe, data)) / 2e-6
    hd = np.einsum("hij,hj->hi", h, dqe)
    assert np.abs(fd - hd).max() < 1e-6 * np.abs(hd).max()
    assert np.abs(g - corot.gradients(qe, data)).max() < 1e-12 * np.abs(g).max()
    _, d = corot.frames(qe, data["chord"])
    sig = np.einsum("hij,hj->hi", data["k"], d)
    _, g_m, h_m, d_m, jac = corot.mixed_terms(qe, sig, data)
    assert np.abs(h_m - h).max() < 1e-12 * np.abs(h).max() and np.abs(g_m - g).max() == 0.0
    # another stress changes only the geometric part: sum_k (sig' - sig)_k grad^2 d_k
    _, _, h_2, _, _ = corot.mixed_terms(qe, sig * 0.0, data)
    assert np.abs(h_2 - h).max() > 1e-3 * np.abs(h).max()
    fd_d = (corot.frames(qe + 1e-6 * dqe, data["chord"])[1] - corot.frames(qe - 1e-6 * dqe, data["chord"])[1]) / 2e-6
    assert np.abs(fd_d - np.einsum("hij,hj->hi", jac, dqe)).max() < 1e-6 and np.allclose(d_m, d)


def test_path_following_solve_one_beam_flat_equals_warm_and_the_4x4_reaches_the_paper_range():
    s = get_sample("1x8-beams")
    red = build_corot(s, FieldSpec(), piece_mm=1.0)
    k = red.node_dof[s.node_names.index("n3_0"), 2]
    cur = beam_currents_for(s, "row3", 27.5)
    flat = solve_static(red, cur)
    warm = solve_static(red, cur, solve_static(red, cur * 0.5).q)
    assert warm.q[k] == pytest.approx(flat.q[k], rel=1e-6) and flat.q[k] > 3.5  # superelements: 0.81 mm
    again = solve_static(red, cur, flat.q)  # settled: a solve from the answer does not move it
    assert np.abs(again.q - flat.q)[red.node_dof.ravel()].max() < 1e-7 and warm.iterations < flat.iterations
    # the tangent kept from the solve that ended at the start makes the first step a chord step
    from metatwin.twin.statics.solver import TangentCache

    cache = TangentCache()
    half = solve_static(red, cur * 0.5, cache=cache)
    bare, kept = solve_static(red, cur * 0.55, half.q), solve_static(red, cur * 0.55, half.q, cache=cache)
    assert np.abs(kept.q - bare.q).max() < 1e-9 and kept.iterations < bare.iterations

    from metatwin.core.network import build_network

    s4 = get_sample("4x4")
    red4 = build_corot(s4, FieldSpec(), piece_mm=1.4)
    volts = np.random.default_rng(0).uniform(0.0, 4.0, s4.n_ports)  # as the benchmark draws them
    i = build_network(s4).current_matrix @ volts
    i *= min(1.0, 27.5 / np.abs(i).max())
    res = solve_static(red4, i)
    z = res.q[red4.node_dof[:, 2]]
    assert res.step_mm < 1e-4 and 0.15 * s4.length_mm < np.abs(z).max() < 0.45 * s4.length_mm


def test_solve_ends_on_a_stable_equilibrium_the_same_from_flat_and_from_rest():
    """On the 2x2 at W0 = S0 = 1.5 V the load path from flat passes bifurcations of the legs'
    out-of-plane states; Newton alone would follow the branch that turns unstable (3 negative
    eigenvalues at its end). The solve leaves such branches downhill, so its answer is a minimum."""
    from metatwin.core.network import build_network
    from metatwin.twin.statics.corot_solver import _unstable_direction

    s = get_sample("2x2-nonlinear")
    red = build_corot(s, FieldSpec())
    target = build_network(s).current_matrix @ np.array([1.5, 0, 0, 0, 1.5, 0, 0, 0])
    rest = solve_static(red, np.zeros(len(s.beams))).q
    flat, warm = solve_static(red, target), solve_static(red, target, rest)
    assert np.array_equal(solve_static(red, target).q, flat.q)  # deterministic, detours included
    for q in (flat.q, warm.q):
        _, _, h = Assembler(red, red.pieces.data(target)).terms(q)
        assert _unstable_direction(h.tocsc()) is None
        w = spla.eigsh(h, k=2, sigma=-1e-2, which="LM", return_eigenvectors=False, tol=1e-8, maxiter=20000)
        assert w.min() > 0
    z = red.node_dof[:, 2]
    du = (flat.q - warm.q)[z]
    # two stable states, 1.2% apart (the legs' out-of-plane states: README, load-path dependence)
    assert np.abs(du).max() < 0.02 * np.abs((flat.q - rest)[z]).max()


def test_twin_backend_runs_the_corotational_model_and_renders_it():
    from metatwin.core.errors import ConfigError
    from metatwin.twin.backend import SimSpec, open_twin

    s = get_sample("2x2-nonlinear")
    with open_twin(s, sim=SimSpec(model="corot", piece_mm=1.5)) as twin:
        twin.apply(np.array([2.0, 0, 0, 2.0, 0, 0, 0, 0]))
        dz = twin.node_dz_mm()
        assert dz[0] > 0.5 and dz[3] < -0.5  # the W0-E1 drive lifts n0_0, lowers n1_1
        frame = twin.capture()
        assert frame.left.shape == frame.right.shape and frame.left.std() > 1.0
    with pytest.raises(ConfigError, match=r"sim\.model"):
        open_twin(s, sim=SimSpec(model="bogus"))


def test_load_path_rest_makes_the_shape_a_function_of_the_volts():
    """The 2x2's wide legs have several stable states where segments are slack (README,
    "Load-path dependence"): at W0 = S0 = 3 V the default warm settle ends in another state after
    other drives than straight from 0 V; with ``sim.load_path = "rest"`` every settle starts from
    the 0 V state, so the answer depends on the volts alone. Bad values are refused."""
    from metatwin.core.errors import ConfigError
    from metatwin.core.network import build_network, random_drive
    from metatwin.twin.backend import SimSpec, open_twin

    s = get_sample("2x2-nonlinear")
    a = build_network(s).current_matrix
    target = np.array([3.0, 0, 0, 0, 3.0, 0, 0, 0])
    rng = np.random.default_rng(0)
    before = [random_drive(rng, a) for _ in range(3)]
    spread = {}
    for path in ("warm", "rest"):
        twin = open_twin(s, sim=SimSpec(load_path=path))
        twin.settle(target)
        direct = twin.node_dz_mm()
        ends = []
        for v in before:
            twin.settle(v)
            twin.settle(target)
            ends.append(twin.node_dz_mm())
        spread[path] = max(float(np.abs(e - direct).max()) for e in ends) / float(np.abs(direct).max())
    assert spread["rest"] < 1e-9
    assert spread["warm"] > 0.05  # (24% over six drives: README)
    with pytest.raises(ConfigError, match="load_path"):
        open_twin(s, sim=SimSpec(load_path="sideways"))


def test_node_compliance_is_the_settled_response_to_a_small_vertical_force():
    """``validation.fidelity.node_compliance`` against the model itself: Newton's method on the 2x2's
    equilibrium with a small extra vertical force on node n0_0 moves it by compliance x force."""
    from metatwin.core.network import build_network
    from validation.fidelity import SLACK_DRIVE_2X2, node_compliance

    s = get_sample("2x2-nonlinear")
    volts = list(SLACK_DRIVE_2X2)
    comp = node_compliance(s.name, volts)["compliance_mm_per_mn"]
    red = build_corot(s, FieldSpec())
    a = build_network(s).current_matrix
    q0 = solve_static(red, np.zeros(len(s.beams))).q
    current = a @ np.asarray(volts)
    q = solve_static(red, current, q0).q
    asm = Assembler(red, element_loads(red, current))
    k = int(red.node_dof[s.node_names.index("n0_0"), 2])
    force = 1e-6  # mN (1 nN): well inside the linear response
    qf = q.copy()
    for _ in range(6):
        _, grad, hess = asm.terms(qf)
        grad[k] -= force
        qf = qf - spla.spsolve(hess.tocsc(), grad)
    assert (qf[k] - q[k]) / force == pytest.approx(comp[0], rel=0.01)
