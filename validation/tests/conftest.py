"""Headless EGL rendering for every test, chosen before any test module imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
