"""`SoftwareSource`: an `rs.software_device` (a depth and a color sensor) -> `rs.syncer`.

It runs the SDK's real syncer and alignment without a camera: tests drive the driver through
it, and `record` writes what it plays to a `.db3` recording (`rs.recorder`) that
`PipelineSource(playback=...)` plays back. `scene(i)` gives frame i as `(rgb (H,W,3) uint8,
depth (H,W) uint16)`, or None for "no frame" (a cable pulled, as the capture thread sees it).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .errors import DeviceLostError
from .realsense_config import RealSenseConfig
from .realsense_post import Intrinsics
from .realsense_sdk import DeviceInfo, SourceInfo, device_info, import_rs

Scene = Callable[[int], "tuple[np.ndarray, np.ndarray] | None"]


def d455_like_intrinsics(width: int, height: int) -> tuple[Intrinsics, Intrinsics]:
    """Plausible D455 (color, depth) intrinsics at this resolution (HFOV ~90° color, ~87° depth)."""
    fc, fd = 0.60 * width, 0.55 * width
    color = Intrinsics(width, height, fc, fc, width / 2 - 0.5, height / 2 + 1.5,
                       "inverse_brown_conrady", (0.0,) * 5)
    depth = Intrinsics(width, height, fd, fd, width / 2, height / 2, "brown_conrady", (0.0,) * 5)
    return color, depth


def gradient_scene(width: int, height: int, depth_mm: int = 800) -> Scene:
    """A moving color gradient in front of a flat wall `depth_mm` away."""
    yy, xx = np.mgrid[0:height, 0:width]

    def scene(i: int):
        rgb = np.stack([(xx + i) % 256, (yy + 2 * i) % 256, np.full_like(xx, 128)], -1)
        return rgb.astype(np.uint8), np.full((height, width), depth_mm, np.uint16)
    return scene


class SoftwareSource:
    """A software device with a depth and a color sensor feeding an `rs.syncer`.

    `t0_device_ms` is the first frame's hardware timestamp. Keep it large: with small ones
    (1e6 ms and under) the 2.59.1 syncer stops pairing depth with color after two frames.
    """

    def __init__(self, config: RealSenseConfig, scene: Scene, *, serial: str = "000000000000",
                 depth_units_m: float = 0.001, baseline_m: float = 0.059,
                 intrinsics: tuple[Intrinsics, Intrinsics] | None = None,
                 realtime: bool = True, record: str = "", t0_device_ms: float = 1.0e9):
        self.config, self.scene, self.serial = config, scene, serial
        self.depth_units_m, self.baseline_m = depth_units_m, baseline_m
        self.intrinsics = intrinsics or d455_like_intrinsics(config.width, config.height)
        self.realtime, self.record, self.t0_device_ms = realtime, record, t0_device_ms
        self._rs = import_rs()
        self._dev = self._recorder = self._sync = None
        self._i = 0
        self._t_next = 0.0

    def _rs_intrinsics(self, i: Intrinsics):
        rs = self._rs
        out = rs.intrinsics()
        out.width, out.height, out.fx, out.fy, out.ppx, out.ppy = (
            i.width, i.height, i.fx, i.fy, i.cx, i.cy)
        out.model = getattr(rs.distortion, i.model)
        out.coeffs = list(i.coeffs)
        return out

    def _stream(self, kind, uid: int, fmt, bpp: int, intr: Intrinsics):
        vs = self._rs.video_stream()
        vs.type, vs.index, vs.uid = kind, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = (
            self.config.width, self.config.height, self.config.fps, bpp, fmt)
        vs.intrinsics = self._rs_intrinsics(intr)
        return vs

    def start(self) -> SourceInfo:
        rs = self._rs
        color_i, depth_i = self.intrinsics
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, "Intel RealSense D455 (software device)")
        dev.register_info(rs.camera_info.serial_number, self.serial)
        dev.register_info(rs.camera_info.firmware_version, "0.0.0.0")
        depth_s, color_s = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
        depth_p = depth_s.add_video_stream(self._stream(rs.stream.depth, 0, rs.format.z16, 2, depth_i))
        color_p = color_s.add_video_stream(self._stream(rs.stream.color, 1, rs.format.rgb8, 3, color_i))
        depth_s.add_read_only_option(rs.option.depth_units, self.depth_units_m)
        ext = rs.extrinsics()
        ext.rotation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        ext.translation = [-self.baseline_m, 0.0, 0.0]
        depth_p.register_extrinsics_to(color_p, ext)
        dev.create_matcher(rs.matchers.default)
        self._recorder = rs.recorder(self.record, dev) if self.record else None
        self._sync = rs.syncer()
        self._sensors = ((depth_s, depth_p.as_video_stream_profile(), 2),
                         (color_s, color_p.as_video_stream_profile(), 3))
        for sensor, profile, _ in self._sensors:
            sensor.open(profile)
            sensor.start(self._sync)
        self._dev, self._i, self._t_next = dev, 0, time.monotonic()
        return SourceInfo(device_info(dev, rs), color_i, self.depth_units_m)

    def wait(self, timeout_s: float):
        if self._dev is None:
            raise DeviceLostError("the software device is not started")
        if self.realtime:
            delay = self._t_next - time.monotonic()
            if delay > timeout_s:
                time.sleep(timeout_s)
                return None
            time.sleep(max(0.0, delay))
            self._t_next = max(self._t_next + self.config.frame_period_s, time.monotonic() - 1.0)
        pair = self.scene(self._i)
        if pair is None:
            time.sleep(min(timeout_s, self.config.frame_period_s))
            return None
        self._push(*pair)
        ok, frames = self._sync.try_wait_for_frames(max(1, int(timeout_s * 1000)))
        return frames if ok else None

    def _push(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        rs, i = self._rs, self._i
        t_ms = self.t0_device_ms + i * 1000.0 / self.config.fps
        for (sensor, profile, bpp), pixels in zip(self._sensors, (depth, rgb)):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(pixels)
            f.bpp, f.stride = bpp, self.config.width * bpp
            f.timestamp, f.domain = t_ms, rs.timestamp_domain.hardware_clock
            f.frame_number, f.profile = i, profile
            sensor.on_video_frame(f)
        self._i += 1

    def stop(self) -> None:
        if self._dev is None:
            return
        for sensor, _, _ in self._sensors:
            sensor.stop()
            sensor.close()
        # The recording is complete once the recorder and the device it wraps are gone.
        self._sensors, self._recorder, self._dev, self._sync = (), None, None, None

    @property
    def device(self) -> DeviceInfo:
        return device_info(self._dev, self._rs)
