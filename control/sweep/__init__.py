"""Studies rather than single runs: parameter sweeps over any scenario key, on this machine's
worker processes or as Ray tasks on a cluster, every finished case written at once.

``metatwin sweep SWEEP.toml`` (docs/sweeps.md). From Python::

    from metatwin.control.sweep import load_sweep, run_sweep

    result = run_sweep(load_sweep("scenarios/sweeps/smoke.toml"), "runs/smoke", engine="local", workers=2)
    result.rows["c0000"]["metrics.model.max_abs_error"]
    pyarrow.parquet.read_table("runs/smoke/results.parquet")   # every row

The names below are imported on first use.
"""

from metatwin.core.lazy import lazy_exports

_EXPORTS = {
    "SweepSpec": "metatwin.control.sweep.spec", "Axis": "metatwin.control.sweep.spec",
    "load_sweep": "metatwin.control.sweep.spec",
    "Case": "metatwin.control.sweep.cases", "build_cases": "metatwin.control.sweep.cases",
    "SweepResult": "metatwin.control.sweep.runner", "run_sweep": "metatwin.control.sweep.runner",
    "case_entries": "metatwin.control.sweep.runner",
    "Store": "metatwin.control.sweep.store",
    "CaseTask": "metatwin.control.sweep.worker", "CaseResult": "metatwin.control.sweep.worker",
    "run_case": "metatwin.control.sweep.worker",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
