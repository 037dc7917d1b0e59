"""The simulated device: sample geometry, actuation physics, MuJoCo models and the twin backend.

Importing ``twin`` selects headless EGL rendering for MuJoCo unless the user chose a backend.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
