"""`ManagedProcess`: one worker as an OS process, with its log file, restarts and backoff."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..workers import WorkerSpec

log = logging.getLogger("ecot.supervisor")


class ManagedProcess:
    def __init__(self, spec: WorkerSpec, config_path: Path, log_dir: Path, env: dict | None = None):
        self.spec = spec
        self.config_path = config_path
        self.log_path = log_dir / f"{spec.name}.log"
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.started_at = 0.0
        self.restart_due: float | None = None
        self._log_file = None

    @property
    def name(self) -> str:
        return self.spec.name

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log_file = open(self.log_path, "ab", buffering=0)
        self._log_file.write(f"--- start {time.strftime('%Y-%m-%d %H:%M:%S')} ---\n".encode())
        cmd = [sys.executable, "-m", self.spec.module, "--config", str(self.config_path)]
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        # Own process group: a Ctrl-C at the terminal reaches the supervisor only, which then
        # stops the workers in order.
        self.proc = subprocess.Popen(cmd, stdout=self._log_file, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        self.started_at = time.monotonic()
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM, then SIGKILL after `timeout_s`."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.1f s: killing it", self.name, timeout_s)
                self.proc.kill()
                self.proc.wait(timeout=5.0)
            except ProcessLookupError:  # it exited between the poll and the signal
                pass
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def tail(self, lines: int = 5) -> str:
        """The last lines of its log, for error messages."""
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def last_error_line(self) -> str:
        """The most telling line of its log: the last ERROR line, else the last line."""
        lines = self.tail(40).splitlines()
        errors = [ln for ln in lines if " ERROR " in ln or ln.startswith("ecot-agent: error")]
        chosen = errors[-1] if errors else (lines[-1] if lines else "(no output)")
        return chosen.split(": ", 1)[-1] if " ERROR " in chosen else chosen
