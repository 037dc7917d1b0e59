"""Every model of the mesh against the direct linear frame elements in the small-load limit
(``twin/statics/linear_mesh.py``), and the MuJoCo rods' ribbon orientation.

The ribbon orientation matters: MuJoCo takes a rod's first material director from the body that
holds it, and with the world's axes a rod along y would get it along z, standing the reference's
columns on their edge. On one beam (a row) that does not show; on the 2x2 mesh such a reference
answers a drive with another pattern than the linear mesh (n0_0 -0.022 mm where it is 0.0001 mm
at 0.01 V). These tests hold the rods to the ribbon's orientation.
"""

import mujoco
import numpy as np
import pytest

from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.models.device import device_xml
from metatwin.twin.statics.linear_mesh import linear_node_dz_mm
from metatwin.twin.statics.solver import build_reduced, solve_static
from validation.reference import FineModel, FineSettings

DRIVES_2X2 = ((1.0, 0, 0, 0, 1.0, 0, 0, 0), (1.0, 0, 0, 1.0, 0, 0, 0, 0))  # W0 = S0, W0 = E1 (shape)


@pytest.mark.parametrize(("name", "cut"), [("2x2-nonlinear", ()), ("4x4", ()), ("4x4", ("col1.2", "row2.1"))])
def test_every_rod_of_the_mujoco_device_lies_flat(name, cut):
    """The ribbon's width lies in the plane for rows and columns alike, and for the halves of a
    cut rod (which start inside a serpentine): every edge's first material director (MuJoCo's
    plastic state: t, u per edge) has no z component."""
    xml, rods = device_xml(get_sample(name), ds_mm=0.2, cut=cut, gravity=False)
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    for rod in rods:
        f = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, rod.name)
        n = len(rod.points) - 1
        frames = d.plastic[m.flex_plasticadr[f]:m.flex_plasticadr[f] + 6 * n].reshape(n, 6)
        assert np.abs(frames[:, 5]).max() < 1e-9, rod.name  # u_z
        assert np.abs(np.linalg.norm(frames[:, 3:6], axis=1) - 1).max() < 1e-9
        adr = m.flex_vertadr[f]
        assert np.abs(d.flexvert_xpos[adr:adr + n + 1] - rod.points).max() < 1e-5  # where the rod was put


@pytest.mark.parametrize("joint", ["pin", "rigid"])
def test_superelements_approach_the_linear_mesh_as_the_load_vanishes(joint):
    """At 1e-4 V the condensed 2x2 (no gravity) equals the direct frame elements to 0.5% of the
    largest node height, for two drive patterns and both node joints: the condensation and the
    mesh assembly are exact in the small-load limit."""
    s = get_sample("2x2-nonlinear")
    a = build_network(s).current_matrix
    red = build_reduced(s, FieldSpec(), gravity=False, node_joint=joint)
    for v in DRIVES_2X2:
        i = a @ np.asarray(v)
        ref = linear_node_dz_mm(s, i, node_joint=joint)
        fast = solve_static(red, 1e-4 * i).q[red.node_dof[:, 2]] / 1e-4
        assert np.abs(fast - ref).max() < 5e-3 * np.abs(ref).max(), (v, fast, ref)


def test_the_linear_mesh_obeys_superposition_and_flips_with_the_current():
    s = get_sample("2x2-nonlinear")
    a = build_network(s).current_matrix
    i1, i2 = a @ np.asarray(DRIVES_2X2[0]), a @ np.asarray(DRIVES_2X2[1])
    u1, u2 = linear_node_dz_mm(s, i1), linear_node_dz_mm(s, i2)
    scale = np.abs(u1).max() + 2 * np.abs(u2).max()
    assert np.abs(linear_node_dz_mm(s, i1 + 2 * i2) - (u1 + 2 * u2)).max() < 1e-9 * scale  # (a sparse solve)
    assert np.abs(linear_node_dz_mm(s, -i1) + u1).max() < 1e-12 * scale
    assert np.abs(u1).max() > 1.0  # 1 V: several mm in the linear limit (the sample is soft)


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_the_mujoco_mesh_approaches_the_linear_mesh_at_a_small_drive():
    """The fine MuJoCo 2x2 (ds 0.1 mm, no gravity) at 1 mV, W0 = S0, against the linear mesh: the
    pattern and size agree (within 5% of the largest height; 17 min). This serpentine creeps slowly
    at so small a load: n0_1 = 3.97, 6.13, 7.25, 7.78, 8.00e-3 mm after 10k ... 50k steps, and
    8.04e-3 after 120k (the linear mesh: 8.17e-3, 1.6% more), still moving by more than the 0.2 nm
    criterion, so the settle is not asked to converge; the creep is extrapolated over windows of
    2000 steps (over 200-step windows the extrapolation overshoots to 9.97e-3). With the columns on
    edge, at 10 mV, a serpentine of another layout answers n0_0 = -0.022 mm where the linear mesh
    has 0.0001 mm (-0.29 of the linear mesh's largest height)."""
    s = get_sample("2x2-nonlinear")
    i = build_network(s).current_matrix @ (1e-3 * np.asarray(DRIVES_2X2[0]))
    ref = linear_node_dz_mm(s, i)
    fine = FineModel(s, FieldSpec(), FineSettings(ds_mm=0.1, gravity=False, max_steps=120_000, tol_mm=2e-7,
                                                  check_steps=2000))
    r = fine.settle(i)
    assert np.abs(r.node_z_mm - ref).max() < 0.05 * np.abs(ref).max(), (r.node_z_mm, ref, r.steps)
