"""The capture thread: read a `FrameSource`, post-process, keep the newest frame, and reconnect
with backoff when the source stops delivering.

States: `streaming` (frames arrive), `warming` (after a (re)connect, frames are dropped for
`warmup_s` so auto-exposure settles), `reconnecting` (the source was lost; a new one is opened
from the factory with exponential backoff), `stopped`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

from .errors import DeviceError
from .realsense_config import RealSenseConfig
from .realsense_post import CapturedFrame, FrameProcessor
from .realsense_sdk import FrameSource, SourceInfo

log = logging.getLogger("ecot.realsense")


@dataclass
class CaptureStats:
    frames: int = 0  # delivered (after warm-up)
    warmup_dropped: int = 0
    incomplete: int = 0  # framesets without color or depth
    reconnects: int = 0  # successful reopenings after a loss
    failed_attempts: int = 0  # reopenings that failed
    state: str = "stopped"
    last_error: str = ""


def open_and_warm(source: FrameSource, config: RealSenseConfig, processor: FrameProcessor,
                  stop: threading.Event, stats: CaptureStats) -> SourceInfo:
    """Starts `source` and drops frames for `warmup_s`; `DeviceError` if it delivers nothing."""
    info = source.start()
    try:
        deadline = time.monotonic() + config.warmup_s
        last_frame = time.monotonic()
        delivered = 0
        while not stop.is_set() and (time.monotonic() < deadline or delivered == 0):
            frames = source.wait(config.frame_timeout_s)
            if frames is not None and processor.process(frames, -1) is not None:
                delivered, last_frame = delivered + 1, time.monotonic()
                stats.warmup_dropped += 1
            elif time.monotonic() - last_frame > max(config.frame_timeout_s, 2 * config.warmup_s):
                raise DeviceError(f"{info.device.name} {info.device.serial}: started but "
                                  f"delivered no frames within {config.frame_timeout_s:.1f} s")
    except BaseException:
        source.stop()
        raise
    return info


class CaptureThread:
    """Owns the current source; `on_frame(CapturedFrame)` for each delivered frame."""

    def __init__(self, config: RealSenseConfig, factory: Callable[[], FrameSource],
                 processor: FrameProcessor, on_frame: Callable[[CapturedFrame], None],
                 on_info: Callable[[SourceInfo], None]):
        self.config, self.factory, self.processor = config, factory, processor
        self.on_frame, self.on_info = on_frame, on_info
        self.stats = CaptureStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._source: FrameSource | None = None
        self._seq = 0

    def start(self, source: FrameSource) -> None:
        """Runs on an already opened and warmed-up `source`."""
        self._source = source
        self.stats.state = "streaming"
        self._thread = threading.Thread(target=self._run, name="realsense-capture", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("realsense: the capture thread did not stop within %.1f s", timeout_s)
        self._close_source()
        self.stats.state = "stopped"

    def _close_source(self) -> None:
        source, self._source = self._source, None
        if source is not None:
            source.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._stream()
            except DeviceError as e:
                self.stats.last_error = str(e)
                log.warning("realsense: device lost: %s", e)
            self._close_source()
            if not self._stop.is_set():
                self._reconnect()

    def _stream(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            frames = self._source.wait(self.config.frame_timeout_s)
            now = time.monotonic()
            if frames is None:
                if now - last > self.config.frame_timeout_s:
                    raise DeviceError(f"no frames for {now - last:.1f} s")
                continue
            frame = self.processor.process(frames, self._seq)
            self.stats.incomplete = self.processor.incomplete
            if frame is None:
                continue
            last = now
            self._seq += 1
            self.stats.frames += 1
            self.on_frame(frame)

    def _reconnect(self) -> None:
        self.stats.state = "reconnecting"
        delay = self.config.reconnect_backoff_s
        while not self._stop.wait(delay):
            try:
                source = self.factory()
                info = open_and_warm(source, self.config, self.processor, self._stop, self.stats)
            except DeviceError as e:
                self.stats.failed_attempts += 1
                self.stats.last_error = str(e)
                log.info("realsense: reconnect failed (next try in %.1f s): %s",
                         min(2 * delay, self.config.reconnect_backoff_max_s), e)
                delay = min(2 * delay, self.config.reconnect_backoff_max_s)
                continue
            if self._stop.is_set():
                source.stop()
                return
            self._source = source
            self.stats.reconnects += 1
            self.stats.state = "streaming"
            log.info("realsense: reconnected to %s %s", info.device.name, info.device.serial)
            self.on_info(info)
            return
