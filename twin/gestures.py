"""The hand's gestures: joint-angle keyframes, and their schedule in time.

A gesture is a pose of the hand's own joints (degrees; names in :data:`HAND_JOINTS`, every joint
not named is at 0, the rest pose: palm flat, fingers straight). A run plays a list of gestures
from the rest pose: each one rises from rest to its pose in ``rise_s``, holds it for ``hold_s``
and returns to rest in ``release_s`` (the next gesture starts there). Between keyframes every
joint follows the minimum-jerk profile

    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5      (tau in [0, 1])

with zero velocity and acceleration at both ends, so the joints, and the palm surface that they
carry (:mod:`metatwin.twin.hand`), move continuously and smoothly in time.

The eight gestures move different fingers (a right hand, palm up): each of the four fingers
flexing alone (``index``, ``middle``, ``ring``, ``little``; the neighbours follow a little, as a
real hand's do: the flexor tendons and the intermetacarpal ligaments couple them), the ``thumb``
opposing, a ``pinch`` (thumb and index), a ``grip`` (every finger half closed) and a ``spread``
(fingers abducted and slightly extended, which flattens the palm below its rest shape). Their
amplitudes keep every palm marker within 7.5 mm of its rest position and the fingers clear of the
markers' lines of sight (no occlusion of the palm at these angles).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError

__all__ = ["FINGERS", "GESTURES", "HAND_JOINTS", "REST", "Schedule", "gesture_pose", "minimum_jerk", "schedule"]

#: the four fingers, one per palm column from -x to +x (right hand, palm up: little finger at -x)
FINGERS = ("little", "ring", "middle", "index")
#: the hand's own joints (deg): per finger flexion at the knuckle (mcp), the middle (pip) and the
#: end joint (dip), and its abduction (abd, + towards +x); the thumb's carpometacarpal flexion
#: (towards the cameras) and opposition (across the palm), and its mcp and ip flexion
HAND_JOINTS: tuple[str, ...] = tuple(
    [f"{f}_{j}" for f in FINGERS for j in ("mcp", "pip", "dip", "abd")]
    + ["thumb_cmc_flex", "thumb_cmc_opp", "thumb_mcp", "thumb_ip"]
)
REST = "rest"


def _finger(name: str, mcp: float, pip: float, dip: float) -> dict[str, float]:
    return {f"{name}_mcp": mcp, f"{name}_pip": pip, f"{name}_dip": dip}


#: gesture name -> joint angles (deg); joints not named stay at 0
GESTURES: dict[str, dict[str, float]] = {
    "index": {**_finger("index", 45, 55, 30), **_finger("middle", 8, 10, 5)},
    "middle": {**_finger("middle", 45, 55, 30), **_finger("index", 8, 10, 5), **_finger("ring", 10, 12, 6)},
    "ring": {**_finger("ring", 45, 55, 30), **_finger("middle", 12, 14, 6), **_finger("little", 14, 16, 8)},
    "little": {**_finger("little", 45, 55, 30), **_finger("ring", 14, 16, 8)},
    "thumb": {"thumb_cmc_flex": 35, "thumb_cmc_opp": 20, "thumb_mcp": 25, "thumb_ip": 20},
    "pinch": {"thumb_cmc_flex": 30, "thumb_cmc_opp": 18, "thumb_mcp": 20, "thumb_ip": 20,
              **_finger("index", 35, 45, 30)},
    "grip": {**{k: v for f in FINGERS for k, v in _finger(f, 26, 36, 22).items()},
             "thumb_cmc_flex": 12, "thumb_cmc_opp": 16, "thumb_mcp": 12, "thumb_ip": 12},
    "spread": {"index_abd": 12, "ring_abd": -6, "little_abd": -14,
               **{f"{f}_mcp": -15 for f in FINGERS}},
}


def gesture_pose(name: str) -> NDArray[np.float64]:
    """(J,) joint angles (deg, :data:`HAND_JOINTS` order) of gesture ``name`` (or ``rest``)."""
    if name == REST:
        return np.zeros(len(HAND_JOINTS))
    try:
        angles = GESTURES[name]
    except KeyError:
        raise ConfigError(f"unknown gesture '{name}'; choose from: {', '.join(GESTURES)}") from None
    return pose_vector(angles)


def pose_vector(angles: Mapping[str, float]) -> NDArray[np.float64]:
    """(J,) joint angles (deg) from a mapping joint name -> deg (missing joints: 0)."""
    out = np.zeros(len(HAND_JOINTS))
    for key, value in angles.items():
        if key not in HAND_JOINTS:
            raise ConfigError(f"unknown hand joint '{key}'; joints are {', '.join(HAND_JOINTS)}")
        out[HAND_JOINTS.index(key)] = float(value)
    return out


def minimum_jerk(tau: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """``10 tau^3 - 15 tau^4 + 6 tau^5`` of ``tau`` clipped to [0, 1]."""
    t = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return np.asarray(t**3 * (10.0 - 15.0 * t + 6.0 * t * t))


@dataclass(frozen=True)
class Schedule:
    """Keyframes: times (n,) (s, increasing), poses (n, J) (deg) and the gesture each segment
    after a keyframe belongs to (n,). Before the first keyframe the first pose holds, after the
    last one the last pose."""

    times_s: NDArray[np.float64]
    poses_deg: NDArray[np.float64]
    labels: tuple[str, ...]

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def pose_at(self, t_s: float) -> NDArray[np.float64]:
        """(J,) joint angles (deg) at ``t_s``: minimum jerk between the surrounding keyframes."""
        t = self.times_s
        if t_s <= t[0]:
            return self.poses_deg[0].copy()
        if t_s >= t[-1]:
            return self.poses_deg[-1].copy()
        k = int(np.searchsorted(t, t_s, side="right")) - 1
        s = float(minimum_jerk((t_s - t[k]) / (t[k + 1] - t[k])))
        return np.asarray(self.poses_deg[k] + s * (self.poses_deg[k + 1] - self.poses_deg[k]))

    def gesture_at(self, t_s: float) -> str:
        """The gesture the hand is making (rising to, holding or releasing) at ``t_s``; ``rest``
        at and before the first keyframe."""
        if t_s <= self.times_s[0]:
            return REST
        k = min(int(np.searchsorted(self.times_s, t_s, side="left")) - 1, len(self.labels) - 1)
        return self.labels[k]

    def frame_times(self, fps: float) -> NDArray[np.float64]:
        """Capture instants (s) at ``fps`` from 0 to the end of the schedule, both included."""
        n = int(np.floor(self.duration_s * fps + 1e-9))
        return np.arange(n + 1, dtype=float) / fps


def schedule(gestures: Sequence[str], rise_s: float = 1.0, hold_s: float = 0.5,
             release_s: float = 1.0) -> Schedule:
    """The hand at rest at t = 0, then each gesture in turn: rest -> pose (``rise_s``), hold
    (``hold_s``), pose -> rest (``release_s``), all in s."""
    if not gestures:
        raise ConfigError("gestures: expected at least one gesture")
    for key, value in (("rise_s", rise_s), ("release_s", release_s)):
        if not value > 0:
            raise ConfigError(f"gestures: {key} must be > 0 s, got {value!r}")
    if not hold_s >= 0:
        raise ConfigError(f"gestures: hold_s must be >= 0 s, got {hold_s!r}")
    rest = gesture_pose(REST)
    times, poses, labels = [0.0], [rest], []
    for name in gestures:
        pose = gesture_pose(name)
        t = times[-1]
        steps = [(rise_s, pose), (hold_s, pose), (release_s, rest)] if hold_s > 0 else [(rise_s, pose),
                                                                                       (release_s, rest)]
        for dt, p in steps:
            t += dt
            times.append(t)
            poses.append(p)
            labels.append(name)
    return Schedule(np.asarray(times), np.asarray(poses), tuple(labels))
