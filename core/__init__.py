"""metatwin's core: what every side shares, pure numpy and scipy.

The errors (one root, one-line messages), the backend contract and its limits, the samples and
their geometry, the resistor network, the ``--set`` overrides. The twin, the rig and the control
layer all build on it; it imports none of them.
"""

from metatwin.core.lazy import lazy_exports

_EXPORTS = {
    "Backend": "metatwin.core.backend", "Frame": "metatwin.core.backend", "Limits": "metatwin.core.backend",
    "check_limits": "metatwin.core.backend",
    "ConfigError": "metatwin.core.errors", "DeviceError": "metatwin.core.errors",
    "LimitError": "metatwin.core.errors", "MetatwinError": "metatwin.core.errors",
    "Network": "metatwin.core.network", "build_network": "metatwin.core.network",
    "random_drive": "metatwin.core.network",
    "PRESETS": "metatwin.core.samples", "Sample": "metatwin.core.samples", "get_sample": "metatwin.core.samples",
    "apply_overrides": "metatwin.core.overrides",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
