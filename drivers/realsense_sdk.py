"""pyrealsense2 glue: importing the SDK, listing devices, and the frame-source seam.

A `FrameSource` is what the capture thread reads: `start()` opens it and returns its
`SourceInfo`, `wait(timeout_s)` returns the next synchronised frameset or None, `stop()`
releases it (idempotent). `PipelineSource` serves a real camera (by serial number) or a
recording (`.db3`/`.bag`); `drivers.realsense_software.SoftwareSource` serves an
`rs.software_device`. Both feed the same `FrameProcessor`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

from .errors import DeviceLostError, DeviceNotFoundError, SdkMissingError
from .realsense_config import RealSenseConfig
from .realsense_post import Intrinsics, intrinsics_of

log = logging.getLogger("ecot.realsense")


def import_rs():
    """The `pyrealsense2` module; `SdkMissingError` saying what to install."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        hint = ("apt-get install -y libusb-1.0-0" if "libusb" in str(e)
                else "pip install 'fast-ecot-agent[realsense]'")
        raise SdkMissingError(f"pyrealsense2 cannot be imported ({e}): {hint}") from None
    return rs


@dataclass(frozen=True)
class DeviceInfo:
    name: str
    serial: str
    firmware: str
    usb_type: str  # "3.2", "2.1", ...; "" when the device does not say (playback, software)
    product_line: str = ""
    physical_port: str = ""


def _info(dev, rs, key) -> str:
    field = getattr(rs.camera_info, key)
    return dev.get_info(field) if dev.supports(field) else ""


def device_info(dev, rs) -> DeviceInfo:
    return DeviceInfo(_info(dev, rs, "name"), _info(dev, rs, "serial_number"),
                      _info(dev, rs, "firmware_version"), _info(dev, rs, "usb_type_descriptor"),
                      _info(dev, rs, "product_line"), _info(dev, rs, "physical_port"))


def list_devices() -> list[DeviceInfo]:
    """The RealSense devices visible now (an empty list when none)."""
    rs = import_rs()
    return [device_info(dev, rs) for dev in rs.context().query_devices()]


def resolve_serial(config: RealSenseConfig) -> str:
    """The serial to open: the configured one if present, else the only camera present."""
    devices = list_devices()
    serials = [d.serial for d in devices]
    if config.serial:
        if config.serial not in serials:
            raise DeviceNotFoundError(
                f"no RealSense with serial {config.serial} (visible: {', '.join(serials) or 'none'});"
                " check the USB 3 cable and `ecot-agent devices`")
        return config.serial
    if not devices:
        raise DeviceNotFoundError("no RealSense camera visible; check the USB 3 cable, the udev "
                                  "rules and `ecot-agent devices`")
    if len(devices) > 1:
        raise DeviceNotFoundError(f"{len(devices)} RealSense cameras visible ({', '.join(serials)}):"
                                  " set camera.serial to the one to use")
    return serials[0]


@dataclass(frozen=True)
class SourceInfo:
    device: DeviceInfo
    intrinsics: Intrinsics  # of the color stream; aligned depth shares them
    depth_scale_m: float  # metres per depth unit (0 without depth)


class FrameSource(Protocol):
    def start(self) -> SourceInfo: ...
    def wait(self, timeout_s: float): ...  # a frameset, or None when none came in time
    def stop(self) -> None: ...


class PipelineSource:
    """An `rs.pipeline` on a real camera (`config.serial`, or the only one), or on a recording
    when `playback` names a file."""

    def __init__(self, config: RealSenseConfig, playback: str = ""):
        self.config = config
        self.playback = playback
        self._rs = import_rs()
        self._pipe = None

    def start(self) -> SourceInfo:
        rs, c = self._rs, self.config
        cfg = rs.config()
        if self.playback:
            cfg.enable_device_from_file(self.playback, repeat_playback=False)
        else:
            cfg.enable_device(resolve_serial(c))
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        if c.depth:
            cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise DeviceNotFoundError(f"cannot start {c.width}x{c.height}@{c.fps} color"
                                      f"{' + depth' if c.depth else ''}: {e}") from None
        self._pipe = pipe
        dev = profile.get_device()
        if self.playback:
            dev.as_playback().set_real_time(True)  # paced like the camera it recorded
        else:
            self._apply_options(dev)
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        scale = 0.0
        if c.depth:
            scale = float(dev.first_depth_sensor().get_depth_scale())
        return SourceInfo(device_info(dev, rs), intrinsics_of(color), scale)

    def _apply_options(self, dev) -> None:
        rs, c = self._rs, self.config
        for sensor in dev.query_sensors():
            self._set(sensor, rs.option.global_time_enabled, 0.0 if c.hardware_timestamps else 1.0)
            if sensor.is_color_sensor() and c.auto_exposure:
                self._set(sensor, rs.option.enable_auto_exposure, 1.0)
            if sensor.is_depth_sensor():
                self._set(sensor, rs.option.emitter_enabled, 1.0)
                if c.depth_units_m:
                    self._set(sensor, rs.option.depth_units, c.depth_units_m)

    @staticmethod
    def _set(sensor, option, value: float) -> None:
        if sensor.supports(option) and not sensor.is_option_read_only(option):
            sensor.set_option(option, value)

    def wait(self, timeout_s: float):
        if self._pipe is None:
            raise DeviceLostError("the pipeline is not started")
        try:
            ok, frames = self._pipe.try_wait_for_frames(max(1, int(timeout_s * 1000)))
        except RuntimeError as e:  # the SDK's error for a device that went away
            raise DeviceLostError(str(e)) from None
        return frames if ok else None

    def stop(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as e:  # already stopped by the SDK after a disconnect
                log.debug("realsense: pipeline stop: %s", e)
