"""`Supervisor`: starts, watches and stops the workers, and runs the episodes.

Workers start in registry order, each waited for until its liveliness token shows (or it exits,
which is a clear error with its last log line). A worker that dies is restarted with backoff;
one that keeps dying ends the run. Stopping brings the arm to hold first (disarm), then stops
the workers in reverse order.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

from ..config import AgentConfig
from ..workers import WorkerSpec, workers_for
from .health import HealthTracker
from .procs import ManagedProcess

log = logging.getLogger("ecot.supervisor")


class SupervisorError(RuntimeError):
    """The run cannot go on; the message says which worker and why."""


class Supervisor:
    def __init__(self, cfg: AgentConfig, config_path: Path, run_dir: Path, health: HealthTracker,
                 stopping: threading.Event, specs: list[WorkerSpec] | None = None,
                 env: dict | None = None):
        self.cfg, self.config_path, self.run_dir = cfg, config_path, run_dir
        self.health, self.stopping = health, stopping
        self.procs = [ManagedProcess(s, config_path, run_dir / "logs", env)
                      for s in (specs if specs is not None else workers_for(cfg))]
        self.failure: str = ""
        self._shutting_down = threading.Event()
        self._monitor = threading.Thread(target=self._watch, name="supervisor-monitor", daemon=True)
        self.events: list[dict] = []  # restarts and deaths, for the run summary

    def proc(self, name: str) -> ManagedProcess:
        return next(p for p in self.procs if p.name == name)

    # -- start -------------------------------------------------------------------------------

    def start_all(self) -> None:
        for p in self.procs:
            if self.stopping.is_set():
                raise SupervisorError("stopped while starting")
            self._start_and_wait(p)
        self._monitor.start()

    def _write_pids(self) -> None:
        """`pids.json` in the run directory: who runs as which process, for operators and tests."""
        pids = {p.name: {"pid": p.pid, "restarts": p.restarts, "log": str(p.log_path)}
                for p in self.procs if p.proc is not None}
        tmp = self.run_dir / "pids.json.tmp"
        tmp.write_text(json.dumps(pids, indent=1))
        tmp.replace(self.run_dir / "pids.json")

    def _start_and_wait(self, p: ManagedProcess) -> None:
        p.start()
        self._write_pids()
        timeout = self.cfg.supervisor.start_timeout_s
        if not self.health.wait_alive(p.name, timeout, still_running=p.alive):
            if not p.alive():
                raise SupervisorError(f"worker {p.name} exited with code {p.returncode()} before "
                                      f"it was ready: {p.last_error_line()} (log: {p.log_path})")
            raise SupervisorError(f"worker {p.name} did not report healthy within {timeout:.0f} s "
                                  f"(log: {p.log_path})")
        log.info("%s is healthy", p.name)

    # -- watch -------------------------------------------------------------------------------

    def _watch(self) -> None:
        sup = self.cfg.supervisor
        while not self._shutting_down.is_set():
            now = time.monotonic()
            for p in self.procs:
                if p.alive() or self._shutting_down.is_set():
                    continue
                if p.restart_due is None:
                    code = p.returncode()
                    if p.restarts >= sup.max_restarts:
                        self.failure = (f"worker {p.name} died {p.restarts + 1} times (last exit "
                                        f"code {code}): {p.last_error_line()} (log: {p.log_path})")
                        log.error("%s", self.failure)
                        self.stopping.set()
                        return
                    delay = min(sup.restart_backoff_s * 2 ** p.restarts, sup.restart_backoff_max_s)
                    p.restart_due = now + delay
                    self.events.append({"worker": p.name, "event": "died", "code": code,
                                        "t_wall": time.time()})
                    log.warning("worker %s died (code %s); restarting in %.1f s",
                                p.name, code, delay)
                elif now >= p.restart_due:
                    p.restart_due = None
                    p.restarts += 1
                    p.stop(0.1)  # closes the old log handle
                    p.start()
                    self._write_pids()
                    self.events.append({"worker": p.name, "event": "restarted",
                                        "t_wall": time.time()})
            self._shutting_down.wait(0.05)

    # -- stop --------------------------------------------------------------------------------

    def stop_all(self, before_stop=None) -> None:
        """`before_stop()` (bring the arm to hold) runs first; then reverse order."""
        if before_stop is not None:
            try:
                before_stop()
            except Exception as e:  # stopping must go on whatever happened
                log.warning("before stop: %s", e)
        self._shutting_down.set()
        if self._monitor.is_alive():
            self._monitor.join(2.0)
        for p in reversed(self.procs):
            p.stop(timeout_s=5.0)
