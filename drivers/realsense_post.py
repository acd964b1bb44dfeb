"""Post-processing shared by every frame source: syncer output -> align -> numpy copies.

`FrameProcessor.process(frameset)` returns a `CapturedFrame` (color RGB, depth aligned to color
in device units with its scale, the device's timestamp and domain, host stamps) or None for an
incomplete set. Pixels are copied out of the SDK's pooled buffers before returning.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

# realsense-ros's mapping of RealSense distortion models to ROS/Foxglove names.
_DISTORTION = {"brown_conrady": "plumb_bob", "inverse_brown_conrady": "plumb_bob",
               "modified_brown_conrady": "plumb_bob", "none": "plumb_bob",
               "kannala_brandt4": "equidistant", "ftheta": "equidistant"}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the color stream (depth is aligned to it), px."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str  # the SDK's name, e.g. inverse_brown_conrady
    coeffs: tuple[float, ...]

    @property
    def distortion_model(self) -> str:
        return _DISTORTION.get(self.model, "plumb_bob")


def intrinsics_of(video_profile) -> Intrinsics:
    """The `Intrinsics` of an `rs.video_stream_profile`."""
    i = video_profile.get_intrinsics()
    return Intrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx),
                      float(i.ppy), str(i.model).rsplit(".", 1)[-1], tuple(float(c) for c in i.coeffs))


@dataclass(frozen=True)
class CapturedFrame:
    seq: int  # this camera's count of delivered frames, from 0, across reconnects
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray | None  # (H, W) uint16, aligned to color; None when depth is off
    depth_scale_m: float  # metres per depth unit (0 without depth)
    t_device_ms: float  # the color frame's device timestamp
    timestamp_domain: str  # hardware_clock | global_time | system_time
    frame_number: int  # the device's own frame counter
    t_capture_mono_ns: int  # host time.monotonic_ns() when the set came out of the SDK
    t_capture_wall_ns: int

    def age_s(self, now_mono_ns: int | None = None) -> float:
        return ((now_mono_ns or time.monotonic_ns()) - self.t_capture_mono_ns) * 1e-9


class FrameProcessor:
    """Aligns depth to color (`rs.align`) and copies a frameset out. One per capture thread."""

    def __init__(self, rs, depth: bool):
        self._rs = rs
        self._depth = depth
        self._align = rs.align(rs.stream.color) if depth else None
        self.incomplete = 0

    def process(self, frameset, seq: int) -> CapturedFrame | None:
        t_mono, t_wall = time.monotonic_ns(), time.time_ns()
        frames = frameset.as_frameset() if hasattr(frameset, "as_frameset") else frameset
        if self._align is not None:
            if not (frames.get_color_frame() and frames.get_depth_frame()):
                self.incomplete += 1
                return None
            frames = self._align.process(frames)
        color = frames.get_color_frame()
        if not color:
            self.incomplete += 1
            return None
        color_px = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        depth_px, scale = None, 0.0
        if self._depth:
            depth = frames.get_depth_frame()
            if not depth:
                self.incomplete += 1
                return None
            depth_px = np.array(np.asanyarray(depth.get_data()), dtype=np.uint16, copy=True)
            scale = float(depth.get_units())
        domain = str(color.get_frame_timestamp_domain()).rsplit(".", 1)[-1]
        return CapturedFrame(seq, color_px, depth_px, scale, float(color.get_timestamp()), domain,
                             int(color.get_frame_number()), t_mono, t_wall)
