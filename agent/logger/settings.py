"""The logger's settings, read from `cfg.logger` with defaults for fields the config may not
have yet (so that the logger runs against any `LoggerConfig` that has `dir` and
`compression`)."""

from __future__ import annotations

from dataclasses import dataclass, fields

GiB = 1 << 30
MiB = 1 << 20


@dataclass(frozen=True)
class LoggerSettings:
    # One MCAP file per episode in this directory (unless the episode names its own path).
    dir: str = "runs"
    # MCAP chunk compression: JPEG frames do not compress further, so lz4 is the cheap default.
    compression: str = "lz4"
    # A chunk is closed at this many uncompressed bytes, or after `flush_s`, whichever is first.
    chunk_bytes: int = 4 * MiB
    # After `kill -9`, at most this many seconds of data are lost (the open chunk).
    flush_s: float = 1.0
    # Long episodes are split into parts of at most this size or this duration.
    rotate_bytes: int = 1 * GiB
    rotate_s: float = 600.0
    # All MCAP files under `dir` are kept under this total; the oldest are deleted first. 0: off.
    disk_budget_bytes: int = 50 * GiB
    # After an episode's end event, keep writing for this long (late actions, commands).
    drain_s: float = 0.3
    # Frames waiting for the disk; beyond this the oldest frame is dropped (never other topics).
    queue_frames: int = 90
    # A hard cap on queued non-frame messages (memory safety); reaching it is logged as an error.
    queue_messages: int = 100_000
    # Foxglove WebSocket live view (foxglove-sdk); loopback unless a host is given.
    live: bool = False
    live_host: str = "127.0.0.1"
    live_port: int = 8765
    # Also record franka-node's raw arm state from `arm.endpoint`, at most at this rate. 0: off.
    arm_state_hz: float = 0.0

    @classmethod
    def from_config(cls, logger_cfg, **overrides) -> "LoggerSettings":
        """Fields of `logger_cfg` that exist override the defaults; then `overrides`."""
        values = {f.name: getattr(logger_cfg, f.name) for f in fields(cls)
                  if hasattr(logger_cfg, f.name)}
        values.update(overrides)
        return cls(**values)
