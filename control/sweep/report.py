"""The end of a sweep: its plots (``DIR/plots/*.png``) and its recording (``DIR/sweep.rrd``), from
every row written so far; a resumed sweep writes them again with its new rows."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from metatwin.control.sweep.store import Store

__all__ = ["write_report"]


def write_report(store: Store, spec: Any, cases: Sequence[Any], rows: dict[str, dict[str, Any]],
                 controllers: Sequence[str]) -> tuple[list[Path], Path]:
    """``(plots, recording)`` written into ``store.root``."""
    from metatwin.control.sweep.plots import write_plots
    from metatwin.control.sweep.record import write_recording

    plots = write_plots(store.root / "plots", spec, cases, rows, controllers)
    rrd = write_recording(store.root / "sweep.rrd", spec, cases, rows, controllers, plots)
    return plots, rrd
