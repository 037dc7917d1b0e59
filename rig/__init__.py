"""The real rig: PCA9685 PWM chips over I2C (smbus2) on a Raspberry Pi, the inverting amplifier's
calibration, the Pi's TCP server with its watchdog, safe state and key (``auth``, ``tls``), the
control computer's client, the webcams, and the hardware-in-the-loop path that drives any plant
through the rig's own code.

The rig imports only :mod:`metatwin.core` (never MuJoCo or the twin), so the Pi needs numpy,
scipy and smbus2 alone. On the Pi::

    from metatwin.rig import ServerConfig, serve
    serve(ServerConfig(bind="0.0.0.0:8765", sample="4x4", key_file="/home/pi/rig.key"))

The names below are imported on first use.
"""

from metatwin.core.lazy import lazy_exports

_EXPORTS = {
    "ServerConfig": "metatwin.rig.server", "serve": "metatwin.rig.server",
    "RigClient": "metatwin.rig.client", "ClientOptions": "metatwin.rig.client",
    "RigBackend": "metatwin.rig.backend", "open_rig": "metatwin.rig.backend",
    "HilBackend": "metatwin.rig.hil", "open_hil": "metatwin.rig.hil",
    "PCA9685": "metatwin.rig.pca9685", "PCA9685Array": "metatwin.rig.pca9685",
    "Amplifier": "metatwin.rig.amplifier", "RigConfig": "metatwin.rig.amplifier",
    "load_config": "metatwin.rig.amplifier",
    "Actuator": "metatwin.rig.actuator",
    "CameraSpec": "metatwin.rig.cameras", "open_stereo": "metatwin.rig.cameras",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
