import numpy as np
import pytest

from metatwin.core.network import beam_resistances_ohm, build_network
from metatwin.core.samples import PRESETS, get_sample


def _slow_reference(sample, volts, cut=()):
    """Nodal analysis by explicit loops and a dense solve (independent of the sparse path)."""
    k = sample.n_nodes
    names = list(sample.node_names)
    res = beam_resistances_ohm(sample)
    a = np.zeros((k, k))
    rhs = np.zeros(k)
    port_v = dict(zip(sample.port_names, volts, strict=True))
    for beam, r in zip(sample.beams, res, strict=True):
        if beam.name in cut:
            continue
        g = 1.0 / r
        for me, other in ((beam.start, beam.end), (beam.end, beam.start)):
            if me not in names:
                continue
            i = names.index(me)
            a[i, i] += g
            if other in names:
                a[i, names.index(other)] -= g
            else:
                rhs[i] += g * port_v[other]
    phi = np.linalg.solve(a, rhs)
    pot = dict(zip(names, phi, strict=True)) | port_v
    return np.array([
        0.0 if b.name in cut else (pot[b.start] - pot[b.end]) / r * 1e3
        for b, r in zip(sample.beams, res, strict=True)
    ])


@pytest.mark.parametrize("name", list(PRESETS))
def test_kirchhoff_current_conserved_at_every_node(name):
    s = get_sample(name)
    net = build_network(s)
    v = np.random.default_rng(1).uniform(0, 4, s.n_ports)
    sol = net.solve(v)
    k = s.n_nodes
    inc = net.incidence.toarray()[:, :k]
    net_out = inc.T @ sol.beam_current_ma  # current leaving each node
    scale = np.abs(sol.beam_current_ma).max()
    assert np.all(np.abs(net_out) <= 1e-9 * scale)
    # total current into the sample through the ports is zero
    assert abs(sol.port_current_ma.sum()) <= 1e-9 * scale


def test_uniform_volts_drive_no_current():
    s = get_sample("4x4")
    sol = build_network(s).solve(np.full(s.n_ports, 3.1))
    assert np.abs(sol.beam_current_ma).max() < 1e-9
    assert np.allclose(sol.node_volts, 3.1)


@pytest.mark.parametrize("cut", [(), ("row1.2",), ("col0.0", "row3.4")])
def test_vectorised_solve_equals_slow_reference(cut):
    s = get_sample("4x4")
    v = np.random.default_rng(2).uniform(0, 4, s.n_ports)
    fast = build_network(s, cut=cut).solve(v).beam_current_ma
    assert np.allclose(fast, _slow_reference(s, v, cut), rtol=1e-10, atol=1e-12)


def test_cut_beam_is_open_circuit():
    s = get_sample("4x4")
    v = np.random.default_rng(3).uniform(0, 4, s.n_ports)
    net = build_network(s, cut=("row1.2",))
    i = net.solve(v).beam_current_ma
    assert i[[b.name for b in s.beams].index("row1.2")] == 0.0


def test_resistance_follows_serpentine_length():
    s = get_sample("4x4")
    r = beam_resistances_ohm(s)
    # rho * s / (w t) with the 20.6 mm serpentine path
    assert 90 < r[0] < 120
    assert np.allclose(r, r[0])
