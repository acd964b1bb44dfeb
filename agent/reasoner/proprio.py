"""The arm's state a twin policy may take with each image (`TwinConfig.proprio_dims`).

One vector, in this order: the measured TCP position in the base frame (m) and the hand's
opening (0 closed .. 1 open, the width over the Franka Hand's 80 mm). The recorder writes the
same quantities into `observation.state` (dims 0, 1, 2 and 6), and the reasoning worker builds it
from the executor's status (`ExecutorStatus.ee_pose`, `gripper_width_m`).
"""

from __future__ import annotations

import collections
import math
import threading

PROPRIO_NAMES = ("x_m", "y_m", "z_m", "gripper_open")
# Where they are in a recording's `observation.state` (x, y, z, roll, pitch, yaw, gripper).
OBSERVATION_STATE_DIMS = (0, 1, 2, 6)
HAND_MAX_WIDTH_M = 0.08


def gripper_open01(width_m: float) -> float:
    """The hand's opening in [0, 1] from its finger width."""
    return min(1.0, max(0.0, float(width_m) / HAND_MAX_WIDTH_M))


def proprio_from(position_m, gripper_width_m: float) -> tuple[float, ...]:
    """(x, y, z, opening) from a TCP position (m) and the finger width (m); ValueError on a
    missing or non-finite value (an arm state not yet read)."""
    xyz = tuple(float(v) for v in tuple(position_m)[:3])
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz) or \
            not math.isfinite(float(gripper_width_m)):
        raise ValueError(f"no usable arm state (position {tuple(position_m)!r}, gripper width "
                         f"{gripper_width_m!r})")
    return (*xyz, gripper_open01(gripper_width_m))


class StateHistory:
    """The arm's recent states by monotonic time, for the one nearest a frame's capture (the
    executor reports at 10 Hz; the frame was taken before it reached the worker). Thread-safe:
    the bus callback puts, the inference thread reads."""

    def __init__(self, keep: int = 32):
        self._items = collections.deque(maxlen=keep)
        self._lock = threading.Lock()

    def put(self, t_mono_ns: int, proprio: tuple[float, ...]) -> None:
        with self._lock:
            self._items.append((int(t_mono_ns), tuple(proprio)))

    def at(self, t_mono_ns: int, max_gap_ns: int) -> tuple[float, ...] | None:
        """The state measured nearest `t_mono_ns`, or None if none is within `max_gap_ns`."""
        with self._lock:
            items = list(self._items)
        if not items:
            return None
        t, best = min(items, key=lambda item: abs(item[0] - t_mono_ns))
        return best if abs(t - t_mono_ns) <= max_gap_ns else None
