"""The physics thread: steps `TwinSim` at its timestep, paced to the wall clock when real-time,
in short batches so that readers get the lock between them."""

from __future__ import annotations

import logging
import threading
import time

from .sim import TwinSim

log = logging.getLogger("sim_twin.physics")

MAX_BATCH = 10  # steps per lock hold
MAX_LAG_S = 0.05  # further behind than this, real time is given up on (counted as an overrun)


class PhysicsLoop:
    def __init__(self, sim: TwinSim, realtime: bool = True):
        self.sim, self.realtime = sim, realtime
        self.steps, self.overruns = 0, 0
        self.achieved_hz = 0.0
        self._window = (time.monotonic(), 0)

    def run(self, stopping: threading.Event) -> None:
        dt = self.sim.dt_s
        start, done = time.monotonic(), 0
        while not stopping.is_set():
            if self.realtime:
                due = int((time.monotonic() - start) / dt) - done
                if due * dt > MAX_LAG_S:
                    self.overruns += 1
                    start, done, due = time.monotonic() - done * dt, done, MAX_BATCH
                if due <= 0:
                    time.sleep(min(0.002, dt))
                    continue
                n = min(due, MAX_BATCH)
            else:
                n = MAX_BATCH
            self.sim.step(n)
            done += n
            self.steps += n
            self._measure()

    def _measure(self) -> None:
        t0, s0 = self._window
        now = time.monotonic()
        if now - t0 >= 2.0:
            self.achieved_hz = (self.steps - s0) / (now - t0)
            self._window = (now, self.steps)
