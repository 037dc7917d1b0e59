import mujoco
import numpy as np
import pytest

from metatwin.core.samples import PRESETS, get_sample
from metatwin.twin.backend import open_twin
from metatwin.twin.cameras import default_camera
from metatwin.twin.models.device import build_device
from metatwin.twin.models.scene import add_scene
from metatwin.twin.perturb import Perturbation


def _step_without_warning(spec, steps=3):
    model = spec.compile()
    data = mujoco.MjData(model)
    for _ in range(steps):
        mujoco.mj_step(model, data)
    bad = {mujoco.mjtWarning(i).name: int(data.warning[i].number) for i in range(len(data.warning))
           if data.warning[i].number}
    assert not bad, bad
    return model


@pytest.mark.parametrize("name", [n for n in PRESETS if n != "8x8"])
def test_every_preset_compiles_and_steps_without_warning(name):
    s = get_sample(name)
    spec, layout = build_device(s, ds_mm=0.3)
    add_scene(spec, s, default_camera(s), layout.node_bodies)
    _step_without_warning(spec)


@pytest.mark.slow
def test_8x8_compiles_and_steps_without_warning():
    s = get_sample("8x8")
    spec, layout = build_device(s, ds_mm=0.3)
    add_scene(spec, s, default_camera(s), layout.node_bodies)
    _step_without_warning(spec, steps=1)


def test_twin_frame_truth_and_nodes_follow_the_fast_model():
    s = get_sample("2x2-nonlinear")
    with open_twin(s) as twin:
        v = np.zeros(s.n_ports)
        v[:2] = 1.5
        twin.apply(v)
        frame = twin.capture()
        model, data = twin.mujoco_model()
        from metatwin.twin.models.device import build_device as _bd

        _, layout = _bd(s, twin.sim.render_ds_mm)
        xyz = np.array([data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b)]
                        for b in layout.node_bodies])
    assert frame.left.shape == frame.right.shape and frame.left.dtype == np.uint8
    assert np.allclose(xyz, frame.truth_mm, atol=1e-9)
    assert np.abs(frame.truth_dz_mm).max() > 0.1


def test_twin_refuses_out_of_limit_volts_and_keeps_state():
    from metatwin.core.errors import LimitError

    s = get_sample("4x4")
    twin = open_twin(s, perturbation=Perturbation(cut=("row1.2",)))
    before = twin.node_dz_mm()
    for bad in (np.full(16, 4.5), np.r_[4.0, np.zeros(15)] * 2, np.r_[np.nan, np.zeros(15)]):
        with pytest.raises(LimitError):
            twin.apply(bad)
    assert np.array_equal(twin.node_dz_mm(), before)
