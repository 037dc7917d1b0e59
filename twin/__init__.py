"""The simulated device: actuation physics, mechanics models, the MuJoCo scene, cameras and the
twin backend.

Ten lines rehearse a drive::

    from metatwin.twin import FieldSpec, build_network, get_sample, open_twin

    sample = get_sample("4x4")
    with open_twin(sample, field=FieldSpec(tesla=0.224)) as twin:
        twin.apply(volts)                       # checked against the limits, then settled
        print(twin.node_dz_mm())                # (K,) node displacements, mm
    build_network(sample).current_matrix        # (B, P) beam mA per port volt

Importing ``metatwin.twin`` selects headless EGL rendering for MuJoCo unless the user chose a
backend; the names below are imported on first use.
"""

import os

from metatwin.core.lazy import lazy_exports

os.environ.setdefault("MUJOCO_GL", "egl")

_EXPORTS = {
    "get_sample": "metatwin.core.samples", "Sample": "metatwin.core.samples",
    "build_network": "metatwin.core.network", "Network": "metatwin.core.network",
    "FieldSpec": "metatwin.twin.actuation.field",
    "CameraSpec": "metatwin.twin.cameras",
    "Perturbation": "metatwin.twin.perturb",
    "SimSpec": "metatwin.twin.mechanics", "Mechanics": "metatwin.twin.mechanics",
    "get_model": "metatwin.twin.mechanics", "model_names": "metatwin.twin.mechanics",
    "TwinBackend": "metatwin.twin.backend", "open_twin": "metatwin.twin.backend",
    "TwinConfig": "metatwin.twin.config", "twin_config": "metatwin.twin.config",
    "Damping": "metatwin.twin.dynamics", "Response": "metatwin.twin.dynamics",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
