"""Headless EGL rendering for every test, chosen before any test module imports mujoco; and the
checkout's ``validation`` package importable by its own path. (Not the checkout's root on
sys.path: that would also expose the folders twin/, rig/, control/, core/ as top-level packages
and hide a module that names one of them instead of ``metatwin.<name>``.)"""

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

if "validation" not in sys.modules:
    _pkg = Path(__file__).resolve().parents[1] / "validation"
    _spec = importlib.util.spec_from_file_location("validation", _pkg / "__init__.py",
                                                   submodule_search_locations=[str(_pkg)])
    sys.modules["validation"] = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(sys.modules["validation"])
