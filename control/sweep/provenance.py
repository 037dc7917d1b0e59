"""What produced a sweep's numbers: the installed metatwin version and, from a checkout, its commit."""

from __future__ import annotations

import subprocess
from pathlib import Path

__all__ = ["git_commit", "metatwin_version"]


def metatwin_version() -> str:
    """The installed distribution's version ("" when metatwin is not installed)."""
    try:
        from importlib.metadata import version

        return version("metatwin")
    except Exception:
        return ""


def git_commit(path: Path | None = None) -> str | None:
    """The commit of the checkout that holds the metatwin sources (``<sha>`` or ``<sha>-dirty``
    when tracked files differ from it), or None outside a git checkout or without git."""
    here = path or Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=20, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}-dirty" if dirty else sha or None
