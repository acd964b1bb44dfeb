"""`HealthTracker`: which workers are alive, from their liveliness tokens."""

from __future__ import annotations

import threading
import time

import zenoh

from ..bus.keys import Keys


class HealthTracker:
    def __init__(self, session: zenoh.Session, keys: Keys):
        self._keys = keys
        self._cv = threading.Condition()
        self._alive: set[str] = set()
        self.lost: dict[str, int] = {}  # worker -> times its token went away
        self._listeners: list = []  # callback(name, alive), on Zenoh's thread
        self._sub = session.liveliness().declare_subscriber(
            keys.health_all, self._on_sample, history=True)

    def _on_sample(self, sample) -> None:
        name = self._keys.worker_of(str(sample.key_expr))
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)
                self.lost[name] = self.lost.get(name, 0) + 1
            self._cv.notify_all()
            listeners = list(self._listeners)
        for callback in listeners:
            callback(name, sample.kind == zenoh.SampleKind.PUT)

    def on_change(self, callback) -> None:
        """`callback(worker, alive)` whenever a token appears or goes; it must return quickly."""
        with self._cv:
            self._listeners.append(callback)

    def alive(self, name: str) -> bool:
        with self._cv:
            return name in self._alive

    def wait_alive(self, name: str, timeout_s: float, still_running=lambda: True) -> bool:
        """Waits for `name`'s token; False on timeout or once `still_running()` is False."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while name not in self._alive:
                left = deadline - time.monotonic()
                if left <= 0 or not still_running():
                    return False
                self._cv.wait(min(left, 0.1))
            return True

    def close(self) -> None:
        self._sub.undeclare()
