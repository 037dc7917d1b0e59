"""Learning a moving hand (paper Fig. 5a): the sample tracks the palm of a hand, frame by frame.

A second stereo pair measures a 4 x 4 grid of markers on a palm (pitch a0 = 15 mm); each captured
frame's marker displacements, scaled onto the sample, are the target of that frame; the loop
starts from the last frame's result (its volts, and for the Jacobian-update loop its Jacobian)
and stops at the paper's target descent or after 3 iterations.

- :mod:`.config`: the scenario's ``[tracking]`` table;
- :mod:`.palm`: the palm grid, its stereo measurement and the mapping palm -> sample;
- :mod:`.hands`: the hand's frames: the twin's hand playing its gestures, or real cameras;
- :mod:`.loop`: the per-frame loops, the stopping rule, the lag;
- :mod:`.record`: the recording's layout and the hand's entities;
- :mod:`.run`: the run of a tracking scenario (called by :func:`metatwin.control.run.run_scenario`).
"""

from metatwin.core.lazy import lazy_exports

_EXPORTS = {
    "Tracking": "metatwin.control.tracking.config", "TrackingConfig": "metatwin.control.tracking.config",
    "parse_tracking": "metatwin.control.tracking.config",
    "PalmMapping": "metatwin.control.tracking.palm", "palm_grid": "metatwin.control.tracking.palm",
    "palm_measure": "metatwin.control.tracking.palm",
    "TwinHand": "metatwin.control.tracking.hands", "CameraHand": "metatwin.control.tracking.hands",
    "render_board_pairs": "metatwin.control.tracking.hands",
    "FrameRule": "metatwin.control.tracking.loop", "FrameResult": "metatwin.control.tracking.loop",
    "track": "metatwin.control.tracking.loop",
    "run_tracking": "metatwin.control.tracking.run",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
