"""The bounded hand-off between Zenoh's callback thread and the writer thread.

`push()` never blocks and never waits for the disk: a publisher is never slowed by the logger.
Frames and everything else queue separately; when the disk falls behind, the oldest frame is
dropped first. Actions, commands and safety events are never dropped for a frame; only if
`max_messages` of them pile up (memory safety) is the oldest one dropped, with an error.
Every drop is counted per key.
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from dataclasses import dataclass

log = logging.getLogger("ecot.logger")


@dataclass(slots=True)
class Item:
    seq: int  # arrival order
    key: str
    payload: bytes
    log_ns: int  # wall clock at arrival
    recv_mono_ns: int
    droppable: bool


class DropQueue:
    def __init__(self, max_frames: int = 90, max_messages: int = 100_000):
        self.max_frames = max_frames
        self.max_messages = max_messages
        self._frames: collections.deque[Item] = collections.deque()
        self._others: collections.deque[Item] = collections.deque()
        self._cond = threading.Condition()
        self._seq = itertools.count()
        self.drops: dict[str, int] = {}
        self.pushed = 0
        self.closed = False
        self._last_error = 0.0

    def push(self, key: str, payload: bytes, droppable: bool) -> None:
        item = Item(next(self._seq), key, payload, time.time_ns(), time.monotonic_ns(), droppable)
        with self._cond:
            self.pushed += 1
            if droppable:
                self._frames.append(item)
                if len(self._frames) > self.max_frames:
                    self._drop(self._frames.popleft())
            else:
                self._others.append(item)
                if len(self._others) > self.max_messages:
                    self._drop(self._others.popleft())
                    now = time.monotonic()
                    if now - self._last_error > 1.0:
                        self._last_error = now
                        log.error("logger: %d non-frame messages queued: the disk cannot keep "
                                  "up; dropping the oldest (see drops in the file)",
                                  self.max_messages)
            self._cond.notify()

    def _drop(self, item: Item) -> None:
        self.drops[item.key] = self.drops.get(item.key, 0) + 1

    def pop(self, timeout: float) -> Item | None:
        """The oldest queued item, or None after `timeout` s (or at once when closed and empty)."""
        with self._cond:
            if not self._frames and not self._others and not self.closed:
                self._cond.wait(timeout)
            f, o = self._frames, self._others
            if f and (not o or f[0].seq < o[0].seq):
                return f.popleft()
            if o:
                return o.popleft()
            return None

    def depth(self) -> tuple[int, int]:
        with self._cond:
            return len(self._frames), len(self._others)

    def drops_snapshot(self) -> dict[str, int]:
        with self._cond:
            return dict(self.drops)

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()
