"""One top-level import name, ``metatwin``; one-way layers, enforced by import-linter.

The distribution installs only ``metatwin`` (its folders core/, twin/, rig/, control/ are mapped
into it), so python-control, whose import name is ``control``, lives beside it.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, cwd: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=cwd,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_distribution_provides_only_metatwin():
    dist = importlib.metadata.distribution("metatwin")
    assert (dist.read_text("top_level.txt") or "").split() == ["metatwin"]
    for folder in ("twin", "rig", "control", "core"):
        assert importlib.util.find_spec(f"metatwin.{folder}") is not None


def test_every_package_folder_is_in_the_distribution():
    """A regular (not editable) install ships only the listed packages: each folder with an
    ``__init__.py`` under core/, twin/, rig/ and control/ must be listed in pyproject.toml."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"metatwin." + ".".join(init.parent.relative_to(ROOT).parts)
             for folder in ("core", "twin", "rig", "control") for init in (ROOT / folder).rglob("__init__.py")}
    assert found - listed == set()


def test_python_control_and_metatwin_control_live_side_by_side(tmp_path):
    """With python-control installed (CI installs it), ``import control`` is python-control and
    ``import metatwin.control`` is ours; without it, ``import control`` finds nothing of ours."""
    code = (
        "import importlib.util, json\n"
        "import metatwin.control, metatwin.control.run, metatwin.control.cli.main\n"
        "from metatwin.rig.amplifier import load_config\n"
        "load_config(None)\n"  # the calibration shipped inside the package
        "from metatwin.control import load_scenario, run_scenario\n"
        "spec = importlib.util.find_spec('control')\n"
        "info = {'ours': metatwin.control.__file__, 'control': spec.origin if spec else None}\n"
        "if spec:\n"
        "    import control\n"
        "    info['tf'] = hasattr(control, 'TransferFunction')\n"
        "print(json.dumps(info))\n"
    )
    info = _python(code, tmp_path)
    assert Path(info["ours"]).resolve() == ROOT / "control" / "__init__.py"
    if info["control"] is None:
        pytest.skip("python-control is not installed (CI installs it)")
    assert not Path(info["control"]).resolve().is_relative_to(ROOT)
    assert info["tf"], "import control did not give python-control"


def _lint_imports(tree: Path) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.skip("import-linter is not installed (pip install -e '.[dev]')")
    env = {"PYTHONPATH": str(tree), "PATH": str(exe.parent)}
    return subprocess.run([str(exe), "--config", str(tree / "pyproject.toml"), "--no-cache"], capture_output=True,
                          text=True, timeout=300, cwd=tree, env=env)


def test_a_wrong_import_breaks_the_layer_contracts(tmp_path):
    """A copy of the package with the twin importing the control layer fails ``lint-imports``
    (the contracts of pyproject.toml), and the same copy without that import passes."""
    pkg = tmp_path / "metatwin"
    for folder in ("core", "twin", "rig", "control"):
        shutil.copytree(ROOT / folder, pkg / folder, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    ok = _lint_imports(tmp_path)
    assert ok.returncode == 0, ok.stdout[-2000:] + ok.stderr[-2000:]
    (pkg / "twin" / "wrong.py").write_text("from metatwin.control.run import run_scenario\n")
    (pkg / "rig" / "heavy.py").write_text("import mujoco\n")
    bad = _lint_imports(tmp_path)
    assert bad.returncode != 0
    assert "metatwin.twin.wrong -> metatwin.control.run" in bad.stdout
    assert "metatwin.rig is not allowed to import mujoco" in bad.stdout
