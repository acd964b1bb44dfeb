"""`RealSenseCamera`: a D455 (or any frame source) with an explicit lifecycle.

    camera = RealSenseCamera(RealSenseConfig(serial="123456789012"))
    with camera:                                  # connect(): open, warm up, start capturing
        frame = camera.read(timeout_s=1.0)        # the next new frame
        frame = camera.read_latest(max_age_s=0.1) # the newest one, StaleFrameError if older

Color and depth (aligned to color, `depth_scale_m` per unit) come with the device's hardware
timestamp and host stamps. After a USB drop the capture thread reconnects with backoff; in the
meantime reads fail (`StaleFrameError`, `FrameTimeoutError`): a stale frame is never reused.
The constructor opens nothing; pass `source_factory` to read something other than a real camera
(`PipelineSource(config, playback=FILE)`, `SoftwareSource(config, scene)`).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from .errors import (DeviceAlreadyConnectedError, DeviceError, DeviceNotConnectedError, FrameTimeoutError,
                     StaleFrameError)
from .realsense_capture import CaptureStats, CaptureThread, open_and_warm
from .realsense_config import RealSenseConfig
from .realsense_post import CapturedFrame, FrameProcessor, Intrinsics
from .realsense_sdk import DeviceInfo, FrameSource, PipelineSource, SourceInfo, import_rs

__all__ = ["RealSenseCamera", "RealSenseConfig", "CapturedFrame", "Intrinsics", "DeviceInfo"]


class RealSenseCamera:
    def __init__(self, config: RealSenseConfig,
                 source_factory: Callable[[], FrameSource] | None = None):
        self.config = config
        self._factory = source_factory or (lambda: PipelineSource(config))
        self._cv = threading.Condition()
        self._latest: CapturedFrame | None = None
        self._last_read_seq = -1
        self._info: SourceInfo | None = None
        self._capture: CaptureThread | None = None
        self._info_listeners: list[Callable[[SourceInfo], None]] = []

    # -- lifecycle -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._capture is not None

    def connect(self) -> None:
        """Opens the source, warms it up, starts capturing and waits for the first frame;
        `DeviceError` if it cannot."""
        if self._capture is not None:
            raise DeviceAlreadyConnectedError("the camera is already connected")
        rs = import_rs()
        processor = FrameProcessor(rs, self.config.depth)
        capture = CaptureThread(self.config, self._factory, processor, self._on_frame,
                                self._on_info)
        source = self._factory()
        self._info = open_and_warm(source, self.config, processor, threading.Event(),
                                   capture.stats)
        capture.start(source)
        self._capture = capture
        with self._cv:
            self._cv.wait_for(lambda: self._latest is not None, self.config.frame_timeout_s)
        if self._latest is None:
            self.close()
            raise DeviceError(f"{self._info.device.name}: no frame after the warm-up")

    def close(self) -> None:
        """Stops capturing and releases the device. Idempotent."""
        capture, self._capture = self._capture, None
        if capture is not None:
            capture.stop()
        with self._cv:
            self._latest = None
            self._cv.notify_all()

    def __enter__(self) -> "RealSenseCamera":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- what the device is ----------------------------------------------------------------

    def _require(self) -> SourceInfo:
        if self._capture is None or self._info is None:
            raise DeviceNotConnectedError("the camera is not connected: call connect() first")
        return self._info

    @property
    def device(self) -> DeviceInfo:
        return self._require().device

    @property
    def intrinsics(self) -> Intrinsics:
        """Of the color stream; aligned depth shares them."""
        return self._require().intrinsics

    @property
    def depth_scale_m(self) -> float:
        return self._require().depth_scale_m

    @property
    def stats(self) -> CaptureStats:
        self._require()
        return self._capture.stats

    def on_reconnect(self, callback: Callable[[SourceInfo], None]) -> None:
        """`callback(SourceInfo)` after each reconnection (intrinsics may have changed)."""
        self._info_listeners.append(callback)

    # -- reads -----------------------------------------------------------------------------

    def read(self, timeout_s: float, max_age_s: float | None = None) -> CapturedFrame:
        """The next frame not returned by `read` before, waiting up to `timeout_s`
        (`FrameTimeoutError`). One older than `max_age_s` (default `frame_timeout_s`) is
        consumed and raises `StaleFrameError` instead of being handed out late."""
        self._require()
        max_age_s = self.config.frame_timeout_s if max_age_s is None else max_age_s
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._latest is None or self._latest.seq <= self._last_read_seq:
                left = deadline - time.monotonic()
                if left <= 0 or self._capture is None:
                    state = self._capture.stats.state if self._capture else "closed"
                    raise FrameTimeoutError(f"no new frame within {timeout_s:.2f} s ({state})")
                self._cv.wait(left)
            frame = self._latest
            self._last_read_seq = frame.seq
        age = frame.age_s()
        if age > max_age_s:
            raise StaleFrameError(f"frame {frame.seq} is {age * 1e3:.0f} ms old, over "
                                  f"{max_age_s * 1e3:.0f} ms: skipped")
        return frame

    def read_latest(self, max_age_s: float) -> CapturedFrame:
        """The newest frame; `StaleFrameError` if none is younger than `max_age_s`."""
        self._require()
        with self._cv:
            frame = self._latest
        if frame is None:
            raise StaleFrameError("no frame yet")
        age = frame.age_s()
        if age > max_age_s:
            state = self._capture.stats.state if self._capture else "closed"
            raise StaleFrameError(f"the newest frame (seq {frame.seq}) is {age * 1e3:.0f} ms old, "
                                  f"over {max_age_s * 1e3:.0f} ms ({state})")
        return frame

    # -- from the capture thread ------------------------------------------------------------

    def _on_frame(self, frame: CapturedFrame) -> None:
        with self._cv:
            self._latest = frame
            self._cv.notify_all()

    def _on_info(self, info: SourceInfo) -> None:
        self._info = info
        for callback in list(self._info_listeners):
            callback(info)
