"""`FairRLock`: a reentrant lock that waiting threads get in the order they asked for it.

`threading.RLock` is not fair: a thread that releases it and asks again at once (the physics
thread between its batches, when it runs behind real time) takes it back before a waiting
thread wakes. The twin's arm thread then waited 20-400 ms for one reading on a loaded 2-core
host, the arm state it publishes at 100 Hz went more than 0.1 s stale, and the executor
stopped and disarmed (docs/twin.md, "The twin's threads"). Here a release hands the lock
to the longest waiter, so a thread asking again queues behind everyone already waiting.
"""

from __future__ import annotations

import collections
import threading


class FairRLock:
    """Reentrant; first come, first served among waiters; `with lock:` works."""

    def __init__(self):
        self._mutex = threading.Lock()  # guards the fields below, held only briefly
        self._owner: int | None = None
        self._depth = 0
        self._waiters: collections.deque[tuple[int, threading.Lock]] = collections.deque()

    def acquire(self, blocking: bool = True) -> bool:
        me = threading.get_ident()
        with self._mutex:
            if self._owner == me:
                self._depth += 1
                return True
            if self._owner is None and not self._waiters:
                self._owner, self._depth = me, 1
                return True
            if not blocking:
                return False
            gate = threading.Lock()
            gate.acquire()
            self._waiters.append((me, gate))
        gate.acquire()  # the releasing thread made this one the owner, then opened the gate
        return True

    def release(self) -> None:
        with self._mutex:
            if self._owner != threading.get_ident():
                raise RuntimeError("release of a FairRLock this thread does not hold")
            self._depth -= 1
            if self._depth:
                return
            if self._waiters:
                self._owner, gate = self._waiters.popleft()
                self._depth = 1
                gate.release()
            else:
                self._owner = None

    def waiting(self) -> int:
        """How many threads wait for the lock now."""
        with self._mutex:
            return len(self._waiters)

    def __enter__(self) -> FairRLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
