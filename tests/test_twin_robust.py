"""Every command ends in a stable state, over the ranges a study sweeps.

Random (set-up, command) pairs: the set-up drawn from :data:`metatwin.twin.ranges.STUDY_RANGES`
(field 0-0.5 T, uniform or the magnet's field at a pose within +-15 mm and +-30 deg, E_PI
1.5-4 GPa, h_PI 5-12 um, up to 0.5 mg on a beam, up to two cut beams), the command a random
feasible drive settled from the twin's last state. Every settle must return, and its state must
be a stable equilibrium (a positive definite tangent, or a neutral one: a flat valley whose lowest
eigenvalue is above NEUTRAL_CURVATURE), and a Newton step from it below 10 nm. Where the
quasi-static path cannot be followed the twin relaxes the step (``settled_by`` ``descent`` or
``dynamics``: :meth:`metatwin.twin.mechanics.Corotational.settle`).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from metatwin.core.network import random_drive
from metatwin.core.samples import get_sample
from metatwin.twin.backend import open_twin
from metatwin.twin.ranges import STUDY_RANGES, random_setup
from metatwin.twin.statics import corot_solver

#: the most negative curvature (mN mm per mm^2 or rad^2) a state may have and count as neutral:
#: a flat valley (a near-mechanism, e.g. stubs of cut beams), not a saddle; the smallest pivots of
#: a settled 4x4's tangent are ~2e-3
NEUTRAL_CURVATURE = -1e-4


def _is_stable(twin, current_ma) -> tuple[bool, float]:
    """Whether the twin's state is a stable (or neutral) equilibrium: its tangent positive definite,
    or its lowest eigenvalue (shift-invert Lanczos near 0) above NEUTRAL_CURVATURE; and how far
    (mm) a Newton step from it would still move a node: the distance to the equilibrium."""
    asm = corot_solver.Assembler(twin.reduced, corot_solver.element_loads(twin.reduced, current_ma))
    _, grad, hess = asm.terms(twin._q)
    lu = asm.factor(hess)
    if lu is None:
        return False, float("inf")
    if not lu.positive_definite():
        lowest = float(spla.eigsh(hess, k=1, sigma=0.0, which="LM", v0=np.ones(hess.shape[0]),
                                  return_eigenvectors=False)[0])
        if lowest < NEUTRAL_CURVATURE:
            return False, float("inf")
    return True, float(np.abs(lu.solve(-grad)[twin.reduced.node_dof]).max())


def _campaign(name: str, setups: int, commands: int, seed: int) -> dict[str, int]:
    rng = np.random.default_rng(seed)
    how = {"path": 0, "snap": 0, "descent": 0, "dynamics": 0}
    for _ in range(setups):
        setup = random_setup(get_sample(name), rng)
        with open_twin(setup.sample, field=setup.field, perturbation=setup.perturbation) as twin:
            a = twin.network.current_matrix
            for _ in range(commands):
                v = random_drive(rng, a)
                twin.apply(v)  # a failure to settle raises: a bug
                stable, residual = _is_stable(twin, a @ v)
                # within 10 nm of the equilibrium (the stereo resolution is ~6 um)
                assert stable and residual < 1e-5, (setup.describe(), v.tolist(), residual)
                how[twin.last.settled_by] += 1
    return how


def test_random_setups_stay_within_the_study_ranges():
    rng = np.random.default_rng(0)
    s = get_sample("4x4")
    r = STUDY_RANGES
    for _ in range(50):
        st = random_setup(s, rng)
        assert r.tesla[0] <= st.field.tesla <= r.tesla[1]
        assert r.young_gpa[0] <= st.sample.pi.young_gpa <= r.young_gpa[1]
        assert r.thickness_um[0] <= st.sample.pi.thickness_um <= r.thickness_um[1]
        assert abs(st.field.dx_mm) <= 15 and abs(st.field.dy_mm) <= 15 and abs(st.field.dtheta_deg) <= 30
        assert st.perturbation.mass_mg <= 0.5 and len(st.perturbation.cut) <= 2
        assert st.perturbation.mass_beam not in st.perturbation.cut


FAST = ["2x2-nonlinear", "3x3-optical", "1x8-beams"]
SLOW = ["4x4", "8x8"]  # ~1.5 s and ~5 s a large change: in the slow set


@pytest.mark.parametrize("name", [*FAST, *(pytest.param(n, marks=pytest.mark.slow) for n in SLOW)])
def test_twenty_random_commands_end_in_stable_states(name):
    how = _campaign(name, setups=5, commands=4, seed=11)
    assert sum(how.values()) == 20


@pytest.mark.slow
@pytest.mark.parametrize("name", [*FAST, *SLOW])
def test_two_hundred_random_commands_end_in_stable_states(name):
    how = _campaign(name, setups=40, commands=5, seed=12)
    assert sum(how.values()) == 200
