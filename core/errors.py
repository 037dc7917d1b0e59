"""The one root exception of metatwin and its few specialisations.

Every error a user can cause (bad file, bad key, bad value, unsafe command) is raised as a
:class:`MetatwinError` whose message is one line naming the source, the key and what was expected.
The command-line interface prints that line and exits with code 2.
"""

from __future__ import annotations


class MetatwinError(Exception):
    """Root of every error metatwin raises on purpose."""


class ConfigError(MetatwinError):
    """A configuration value (file, key or command-line flag) is missing or invalid."""


class LimitError(MetatwinError):
    """A command would drive the device outside its voltage or current limits; nothing was applied."""


class DeviceError(MetatwinError):
    """A backend (twin, rig, link, camera) failed while doing what was asked."""
