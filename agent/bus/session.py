"""Zenoh sessions for the agent, and `Bus`: typed publish/subscribe that counts bad input.

Default: peer mode, loopback only, multicast scouting off, link lease 1 s. The supervisor opens
the anchor session (`listen=True`) that workers connect to; every session listens on a random
loopback port as well, so that workers link to each other directly and survive the anchor.
Always close a session (context manager): an open one hangs the process at exit.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Callable

import zenoh

from ..config import BusConfig
from .messages import Message, MessageError, decode

log = logging.getLogger("ecot.bus")


class BusError(RuntimeError):
    """The bus could not be opened (a port in use, a bad endpoint, a bad Zenoh config)."""


def zenoh_config(cfg: BusConfig, listen_anchor: bool = False) -> zenoh.Config:
    if cfg.zenoh_config:
        path = Path(cfg.zenoh_config)
        if not path.is_file():
            raise BusError(f"bus.zenoh_config: no such file {path}")
        conf = zenoh.Config.from_file(str(path))
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    listen = [cfg.anchor] if listen_anchor else []
    if cfg.mode == "peer":
        listen.append("tcp/127.0.0.1:0")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    connect = list(cfg.connect) + ([] if listen_anchor else [cfg.anchor])
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(cfg.lease_ms))
    if not listen_anchor:
        # Keep retrying the anchor instead of failing at open: workers may start first.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def open_session(cfg: BusConfig, listen_anchor: bool = False) -> zenoh.Session:
    """A Zenoh session on the agent's bus; `BusError` with the reason if it cannot open."""
    try:
        return zenoh.open(zenoh_config(cfg, listen_anchor))
    except zenoh.ZError as e:
        text = str(e)
        if listen_anchor and ("in use" in text.lower() or "bind" in text.lower()):
            raise BusError(f"bus.anchor {cfg.anchor}: the port is already in use "
                           f"(another agent running?): {text}") from None
        raise BusError(f"cannot open the Zenoh session: {text}") from None


class Bus:
    """Typed pub/sub over one session. Malformed input is counted in `malformed[key]`, logged
    (rate-limited) and dropped."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list = []
        self._lock = threading.Lock()
        self.malformed: dict[str, int] = {}
        self._last_warn = 0.0

    def publisher(self, key: str, *, express: bool = False, drop: bool = False,
                  priority: zenoh.Priority | None = None) -> zenoh.Publisher:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                kwargs = {"express": express}
                kwargs["congestion_control"] = (zenoh.CongestionControl.DROP if drop
                                                else zenoh.CongestionControl.BLOCK)
                if priority is not None:
                    kwargs["priority"] = priority
                pub = self.session.declare_publisher(key, **kwargs)
                self._publishers[key] = pub
            return pub

    def publish(self, key: str, msg: Message, **kwargs) -> None:
        self.publisher(key, **kwargs).put(msg.encode())

    def subscribe(self, key: str, cls: type[Message], callback: Callable[[Message, str], None]):
        """`callback(message, key)` for each valid `cls` message on `key` (may be a wildcard)."""
        def on_sample(sample):
            k = str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except MessageError as e:
                self.count_malformed(k, e)
                return
            try:
                callback(msg, k)
            except Exception:
                log.exception("bus: handler for %s failed", k)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def count_malformed(self, key: str, error: Exception) -> None:
        """Counts and (rate-limited) logs a payload on `key` that was not a valid message."""
        with self._lock:
            self.malformed[key] = self.malformed.get(key, 0) + 1
            now = time.monotonic()
            if now - self._last_warn > 1.0:
                self._last_warn = now
                log.warning("bus: dropped a malformed message on %s (%d so far): %s",
                            key, self.malformed[key], error)

    def total_malformed(self) -> int:
        with self._lock:
            return sum(self.malformed.values())

    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._entities.append(tok)
        return tok

    def close(self) -> None:
        for entity in self._entities + list(self._publishers.values()):
            try:
                entity.undeclare()
            except Exception as e:  # already gone with the session: nothing to release
                log.debug("bus: undeclare: %s", e)
        self._entities.clear()
        self._publishers.clear()
