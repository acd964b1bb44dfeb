"""Which message class each bus key carries, and which topics may be dropped under pressure.

Topics mirror the key space: the MCAP topic of key `ecot/panda1/policy/trace` is
`/ecot/panda1/policy/trace`. Derived topics (poses, transforms, latency spans, logger stats)
sit beside the key they come from.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..bus import messages as m


@dataclass(frozen=True)
class Route:
    cls: type[m.Message] | None  # None: franka-node's raw arm state (not a bus message)
    droppable: bool  # frames only: dropped oldest-first when the disk falls behind
    latched: bool = False  # re-written at the start of every file (camera calibration)


# Patterns relative to ecot/<robot>/, in the order they are tried.
ROUTES: tuple[tuple[str, Route], ...] = (
    (r"camera/[^/]+/(color|depth)", Route(m.Frame, droppable=True)),
    (r"camera/[^/]+/info", Route(m.CameraInfo, droppable=False, latched=True)),
    (r"policy/action", Route(m.Action, droppable=False)),
    (r"policy/trace", Route(m.Trace, droppable=False)),
    (r"policy/instruction", Route(m.Instruction, droppable=False)),
    (r"executor/command", Route(m.Command, droppable=False)),
    (r"executor/status", Route(m.ExecutorStatus, droppable=False)),
    (r"safety/event", Route(m.SafetyEvent, droppable=False)),
    (r"safety/estop", Route(m.EStop, droppable=False)),
    (r"supervisor/episode", Route(m.EpisodeEvent, droppable=False)),
    (r"twin/state", Route(m.TwinState, droppable=False)),
)


ARM_STATE = Route(None, droppable=True)


class Router:
    """`route(key)`: the Route of a key under `ecot/<robot>/`, or None (health, cmd/*)."""

    def __init__(self, root: str):
        self.root = root.rstrip("/") + "/"
        self._compiled = [(re.compile(p + "$"), r) for p, r in ROUTES]
        self._cache: dict[str, Route | None] = {}

    def route(self, key: str) -> Route | None:
        if key in self._cache:
            return self._cache[key]
        found = None
        if key.startswith("franka/") and key.endswith("/state") and key.count("/") == 2:
            found = ARM_STATE
        elif key.startswith(self.root):
            rel = key[len(self.root):]
            found = next((r for rx, r in self._compiled if rx.match(rel)), None)
        if len(self._cache) < 4096:
            self._cache[key] = found
        return found


def topic_of(key: str) -> str:
    return "/" + key.strip("/")
