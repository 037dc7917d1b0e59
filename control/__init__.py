"""The closed loops on top of the twin and the rig: scenarios, targets, the model-driven inverse,
the experiment-driven, hybrid and Broyden loops, the stereo vision, recordings and the CLI.

A rehearsal from Python::

    from metatwin.control import load_scenario, run_scenario

    scn = load_scenario("scenarios/4x4_cut.toml", {"measurement.source": "truth"})
    out = run_scenario(scn, out_dir=Path("runs/cut"))
    out.summary["controllers"]                  # one row per loop: errors, evaluations
    read_rrd(out.rrd)                           # the recording, row by row

The names below are imported on first use.
"""

from metatwin.core.lazy import lazy_exports

_EXPORTS = {
    "Scenario": "metatwin.control.scenario", "load_scenario": "metatwin.control.scenario",
    "build_scenario": "metatwin.control.scenario",
    "RunOutput": "metatwin.control.run", "run_scenario": "metatwin.control.run",
    "open_twin_for": "metatwin.control.plants", "open_plant": "metatwin.control.plants",
    "LinearModel": "metatwin.control.coupling", "load_model": "metatwin.control.coupling",
    "Row": "metatwin.control.rrd", "read_rrd": "metatwin.control.rrd",
    "open_hil": "metatwin.rig.hil",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
