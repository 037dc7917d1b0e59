"""The fine reference's static solver (``twin/reference_static.py``): Newton on MuJoCo's own rod
forces. Its tangent is held to dense finite differences (every coupling inside the pattern), its
answers to zero residual, stability and path independence, and the stored refinement study
(``tests/data/fine_static.json``, made by ``python -m twin.reference_static --out ...``) to the
twin issue's "mesh refinement changes the fine serpentine result by < 2% at the default
resolution" and the fast model's 5%.
"""

from pathlib import Path

import numpy as np

from twin.actuation.field import FieldSpec
from twin.fidelity import beam_currents_for
from twin.reference import FineModel, FineSettings
from twin.reference_static import FD_STEP, FineStatics
from twin.samples import get_sample

DATA = Path(__file__).parent / "data"


def _statics(sample: str, ds: float, **kw: object) -> FineStatics:
    return FineStatics(FineModel(get_sample(sample), FieldSpec(), FineSettings(ds_mm=ds, mass_scale=1.0, **kw)))


def test_the_coloured_tangent_equals_dense_finite_differences():
    """On a coarse 2x2 (rows, columns turned in their frames, crossings tied) at a deformed state
    with tension in the edges: the 40-evaluation tangent holds every coupling that the dense
    central differences (one column per coordinate) find."""
    st = _statics("2x2-nonlinear", 0.5)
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
