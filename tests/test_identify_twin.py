"""The twin's side of the identification: per-beam stiffness factors in both mechanics models, and
the corotational model's own parameter sensitivities against finite differences of full settles
(the 2x2 sample: small and quick)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from metatwin.core.errors import ConfigError
from metatwin.core.network import build_network
from metatwin.core.overrides import apply_overrides
from metatwin.core.samples import get_sample
from metatwin.twin import sensitivity as S
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.backend import open_twin
from metatwin.twin.mechanics import SimSpec
from metatwin.twin.perturb import Perturbation
from metatwin.twin.statics.corot_solver import build_corot
from metatwin.twin.statics.stiffness import parse_stiffness, scale_corot

SAMPLE = get_sample("2x2-nonlinear")
VOLTS = np.array([2.0, 0, 0, 0, 0, 0, 1.5, 0])


@pytest.mark.parametrize("model", ["corot", "superelement"])
def test_a_factor_on_every_beam_is_the_modulus_times_it(model):
    """Every frame element of a segment scales by the factor, so all beams at 0.7 are the sample
    with 0.7 E (an independent route: the section built from the scaled modulus); one beam at 0.5
    changes the shape."""
    every = tuple(f"{b.name}:0.7" for b in SAMPLE.beams)
    sim = SimSpec(model=model)
    scaled = open_twin(SAMPLE, perturbation=Perturbation(stiffness=every), sim=sim)
    softer = open_twin(apply_overrides(SAMPLE, {"pi.young_gpa": 2.5 * 0.7}), sim=sim)
    for twin in (scaled, softer):
        twin.settle(VOLTS)
    assert np.abs(scaled.node_dz_mm() - softer.node_dz_mm()).max() < 1e-8
    assert np.array_equal(scaled.network.current_matrix, softer.network.current_matrix)  # resistance unchanged
    if model == "corot":  # one damaged beam shows in the shape
        beam = [b.name for b in SAMPLE.beams].index("row1.1")
        damaged = scale_corot(softer.reduced, {beam: 0.5})
        q = softer.mechanics.settle(damaged, softer.beam_current_ma, None, tol_mm=1e-9, cache=None).q
        nz = damaged.node_dof[:, 2]
        assert np.abs((q[nz] - softer.rest_node_z_mm()) - softer.node_dz_mm()).max() > 0.05


def test_stiffness_entries_are_checked():
    assert parse_stiffness(("row1.2:0.6", "col0.1:2")) == (("row1.2", 0.6), ("col0.1", 2.0))
    for bad in (("row1.2",), ("row1.2:0",), ("row1.2:x",), ("row1.2:0.5", "row1.2:0.6"), ("row1.2:1000",)):
        with pytest.raises(ConfigError):
            Perturbation(stiffness=bad)
    with pytest.raises(ConfigError, match=r"no beam named 'row9\.9'"):
        open_twin(SAMPLE, perturbation=Perturbation(stiffness=("row9.9:0.5",)))


@pytest.fixture(scope="module")
def magnet_model():
    field = FieldSpec(model="magnet", dx_mm=3.0, dy_mm=-2.0, dtheta_deg=5.0)
    model = build_corot(SAMPLE, field)
    current = build_network(SAMPLE).current_matrix @ VOLTS
    q = SimSpec().mechanics.settle(model, current, None, tol_mm=1e-10, cache=None).q
    return field, model, current, q


def _settled(model, current, q0):
    return SimSpec().mechanics.settle(model, current, q0, tol_mm=1e-10, cache=None).q


def test_the_tensors_without_a_rebuild_are_the_builds(magnet_model):
    field, model, _, _ = magnet_model
    again = S.LorentzMap(model)(field)
    for key in S.LOAD_KEYS:
        assert np.abs(again[key] - model.pieces.per_ma[key]).max() <= 1e-13 * np.abs(model.pieces.per_ma[key]).max()
    beam = [b.name for b in SAMPLE.beams].index("row1.1")
    heavy = build_corot(SAMPLE, field, point_masses=(("row1.1", 0.37, 0.5),))
    unit, end = S.point_mass_fixed(model, beam, 0.37)
    for key in S.LOAD_KEYS:
        assert np.abs(heavy.pieces.fixed[key] - model.pieces.fixed[key] - 0.5 * unit[key]).max() < 1e-15
    assert np.abs(heavy.pieces.end_mass_mg - model.pieces.end_mass_mg - 0.5 * end).max() < 1e-14


def test_sensitivities_equal_finite_differences_of_full_settles(magnet_model):
    """dq/dp = -H^-1 dg/dp at the equilibrium against (q(p + h) - q(p)) / h of settled models,
    for the field strength, Young's modulus, a beam's factor, a point mass and the pose."""
    field, model, current, q = magnet_model
    nz = model.node_dof[:, 2]
    tangent = S.EquilibriumTangent(model, q, current)
    pcs = model.pieces
    h = 1e-4
    beam = [b.name for b in SAMPLE.beams].index("row1.1")
    unit, _ = S.point_mass_fixed(model, beam, 0.37)
    cases = {
        "ln B": (S.tensor_gradients(model, q, loads=S.current_loads(model, pcs.per_ma, current)),
                 S.with_tensors(model, per_ma={k: v * np.exp(h) for k, v in pcs.per_ma.items()})),
        "ln E": (S.tensor_gradients(model, q, k=pcs.const["k"]),
                 S.with_tensors(model, k=pcs.const["k"] * np.exp(h))),
        "ln s(row1.1)": (S.tensor_gradients(model, q, k=pcs.const["k"], groups=[pcs.beam_of == beam])[:, 0],
                         scale_corot(model, {beam: np.exp(h)})),
        "mass": (S.tensor_gradients(model, q, loads=unit),  # (the unit tensors are the build's: above)
                 S.with_tensors(model, fixed={k: v + h * unit[k] for k, v in pcs.fixed.items()})),
    }
    for name, (rhs, moved) in cases.items():
        analytic = tangent.sensitivity(rhs)[nz]
        fd = (_settled(moved, current, q)[nz] - q[nz]) / h
        assert np.abs(analytic - fd).max() < 2e-3 * np.abs(fd).max() + 1e-6, name
    step = 1e-3
    hi = S.lorentz_per_ma(model, dataclasses.replace(field, dx_mm=3.0 + step))
    lo = S.lorentz_per_ma(model, dataclasses.replace(field, dx_mm=3.0 - step))
    d_per = {k: (hi[k] - lo[k]) / (2 * step) for k in hi}
    analytic = tangent.sensitivity(S.tensor_gradients(model, q, loads=S.current_loads(model, d_per, current)))[nz]
    moved = S.with_tensors(model, per_ma=S.LorentzMap(model)(dataclasses.replace(field, dx_mm=3.0 + 0.01)))
    fd = (_settled(moved, current, q)[nz] - q[nz]) / 0.01
    assert np.abs(analytic - fd).max() < 2e-2 * np.abs(fd).max()


@pytest.mark.slow
def test_the_first_mode_is_the_linear_meshs():
    """Slow (~5 s): flat and unloaded, the corotational twin's first mode (the time response's
    information) equals the independent linear frame mesh's (docs/physics.md: 30.76 Hz on the 1x8
    beams)."""
    from metatwin.twin.statics.linear_mesh import linear_first_frequency_hz

    sample = get_sample("1x8-beams")
    model = build_corot(sample, FieldSpec(), gravity=False)
    assert S.first_mode_hz(model, np.zeros(model.n_dof)) == pytest.approx(linear_first_frequency_hz(sample), rel=0.01)


def test_the_adjoint_rows_are_the_columns(magnet_model):
    """Node rows of -H^-1 dg/dp by the adjoint (one solve per node) equal those of the columns."""
    _, model, current, q = magnet_model
    tangent = S.EquilibriumTangent(model, q, current)
    pcs = model.pieces
    groups = [pcs.beam_of == b for b in range(len(SAMPLE.beams))]
    rhs = S.tensor_gradients(model, q, k=pcs.const["k"], groups=groups)  # 12 columns, 4 node rows
    nz = model.node_dof[:, 2]
    assert np.abs(tangent.rows(nz, rhs) - tangent.sensitivity(rhs)[nz]).max() < 1e-9 * np.abs(rhs).max()
