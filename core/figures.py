"""Printing a benchmark's figures: JSON for tools, one aligned ``name value`` line each for people."""

from __future__ import annotations

import json
import sys
from typing import Any, TextIO


def emit_figures(figures: dict[str, Any], json_out: bool, out: TextIO | None = None) -> None:
    """Write ``figures`` as indented JSON, or as ``name value`` lines (numbers to 4 significant
    digits; other values as they print)."""
    stream = out or sys.stdout
    if json_out:
        json.dump(figures, stream, indent=1)
        stream.write("\n")
        return
    for key, value in figures.items():
        text = f"{value:.4g}" if isinstance(value, int | float) else str(value)
        stream.write(f"{key:<32} {text}\n")
