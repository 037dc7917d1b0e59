"""``rig/`` must not import mujoco; the Pi server must not need OpenCV or the renderer either."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

import metatwin.rig

HEAVY = ("mujoco", "cv2", "rerun", "magpylib")


def _imported_after(code: str) -> dict[str, bool]:
    probe = f"import sys, json\n{code}\nprint(json.dumps({{m: m in sys.modules for m in {HEAVY!r}}}))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_no_rig_module_imports_mujoco():
    names = sorted(m.name for m in pkgutil.iter_modules(metatwin.rig.__path__))
    assert {"pca9685", "emulator", "server", "client", "hil", "backend", "bench"} <= set(names)
    loaded = _imported_after("\n".join(f"import metatwin.rig.{n}" for n in names))
    assert not loaded["mujoco"], "a rig module imported mujoco"
    assert not loaded["rerun"] and not loaded["magpylib"]


def test_the_pi_server_needs_neither_opencv_nor_mujoco():
    # what `python -m metatwin.rig.server` and `metatwin rig serve` load before serving (the Pi has smbus2 and numpy)
    code = ("import metatwin.rig.server, metatwin.rig.actuator, metatwin.rig.emulator, metatwin.rig.amplifier\n"
            "import metatwin.control.cli.rig, metatwin.core.network, metatwin.core.samples\n"
            "from metatwin.control.cli import build_parser\nbuild_parser()")
    loaded = _imported_after(code)
    assert not any(loaded.values()), loaded
