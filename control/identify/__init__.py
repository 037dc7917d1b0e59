"""Identifying the twin's physical parameters from a bench's measurements (``metatwin identify``).

From measured node heights (a fresh probe set, or a run folder's recording), a nonlinear least
squares fit with the twin in the loop finds the field's strength and the sample's pose in the
magnet, the polyimide's stiffness, per-beam stiffness factors (a damaged beam), an added mass and
the stereo rig's scale; it reports what the data fix, each with a 95% interval, and the
combinations the data fix where a parameter alone is not fixed; and writes the fitted twin as a
parameter file every command takes (``--params``). docs/identify.md.

The names below are imported on first use.
"""

from metatwin.core.lazy import lazy_exports

_EXPORTS = {
    "Drives": "metatwin.control.identify.data",
    "FitKey": "metatwin.control.identify.keys", "TwinSetup": "metatwin.control.identify.keys",
    "parse_fit": "metatwin.control.identify.keys", "with_values": "metatwin.control.identify.keys",
    "FitResult": "metatwin.control.identify.fit", "fit_twin": "metatwin.control.identify.fit",
    "TwinChain": "metatwin.control.identify.predict",
    "analyse": "metatwin.control.identify.analysis",
    "get_mapper": "metatwin.control.identify.fanout",
    "IdentifyOptions": "metatwin.control.identify.session", "identify": "metatwin.control.identify.session",
    "start_setup": "metatwin.control.identify.session", "write_result": "metatwin.control.identify.session",
    "merge_params": "metatwin.control.identify.paramfile", "params_overrides": "metatwin.control.identify.paramfile",
    "params_record": "metatwin.control.identify.paramfile", "read_params": "metatwin.control.identify.paramfile",
    "write_params": "metatwin.control.identify.paramfile",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
