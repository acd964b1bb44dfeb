"""A tiny systemd notify client: datagrams to `$NOTIFY_SOCKET` (a leading `@` is an abstract
socket). With no `$NOTIFY_SOCKET` (not under systemd) every call is a no-op returning False.

    notify = Notifier.from_env()
    ...run preflight...
    notify.ready("preflight passed")            # Type=notify: systemd marks the unit started
    pinger = notify.watchdog_pinger()           # from WATCHDOG_USEC; None without WatchdogSec=
    while running:
        ...supervise...
        if pinger: pinger.maybe_ping()          # WATCHDOG=1 at half the watchdog interval
    notify.stopping("SIGTERM")
"""

from __future__ import annotations

import os
import socket
import time
from typing import Mapping

__all__ = ["Notifier", "WatchdogPinger", "watchdog_interval_s"]


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """systemd's watchdog timeout (`WATCHDOG_USEC`) in s, if it is meant for this process."""
    env = os.environ if environ is None else environ
    usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None  # set for another process (our parent): not ours to ping
    return int(usec) / 1e6


class Notifier:
    def __init__(self, socket_path: str = "", environ: Mapping[str, str] | None = None):
        self.address = socket_path
        self._environ = dict(os.environ if environ is None else environ)
        self._sock: socket.socket | None = None
        self.sent = 0

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Notifier":
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET", ""), env)

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, *assignments: str) -> bool:
        """Sends `KEY=VALUE` lines in one datagram; False when not under systemd."""
        if not self.address:
            return False
        addr = self.address
        if addr.startswith("@"):
            addr = "\0" + addr[1:]
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.sendto("\n".join(assignments).encode(), addr)
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def extend_timeout(self, seconds: float) -> bool:
        """Asks for more start/stop time (a slow model load before READY)."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    def watchdog_pinger(self) -> "WatchdogPinger | None":
        interval = watchdog_interval_s(self._environ)
        if not self.address or interval is None:
            return None
        return WatchdogPinger(self, interval)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class WatchdogPinger:
    """Sends WATCHDOG=1 at most every `interval_s / 2`; call `maybe_ping()` from the main loop,
    so a hung loop stops the pings and systemd restarts the service."""

    def __init__(self, notifier: Notifier, interval_s: float):
        self.notifier, self.interval_s = notifier, interval_s
        self.period_s = interval_s / 2
        self._last = float("-inf")

    def maybe_ping(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now - self._last < self.period_s:
            return False
        self._last = now
        return self.notifier.watchdog()
