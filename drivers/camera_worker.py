"""The camera worker: a D455 on the agent's bus.

    python -m drivers.camera_worker --config configs/real.yaml [--playback FILE.db3]

Publishes `Frame` on ecot/<robot>/camera/<name>/color (JPEG or rgb8 per `camera.encoding`) and
/depth (z16, aligned to color, `depth_scale_m` per unit), express and drop-on-congestion, and
`CameraInfo` (the color intrinsics) on /info once a second and after each reconnection. It
declares its health token after the first frame. `--playback` replays a recording instead of a
camera (a bench test with no hardware). This module is the one place in drivers/ that uses the
agent's bus.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Callable

from agent.bus.keys import Keys
from agent.bus.messages import CameraInfo, Frame
from agent.bus.session import Bus
from agent.config import CameraConfig

from .errors import FrameTimeoutError, StaleFrameError
from .frame_codec import encode_color, encode_depth
from .realsense import RealSenseCamera
from .realsense_config import RealSenseConfig
from .realsense_post import CapturedFrame, Intrinsics
from .realsense_sdk import PipelineSource

log = logging.getLogger("ecot.camera")

INFO_PERIOD_S = 1.0


def realsense_config(camera: CameraConfig, **overrides) -> RealSenseConfig:
    """The driver's settings for the run config's `camera:` section."""
    return RealSenseConfig(width=camera.width, height=camera.height, fps=camera.fps,
                           depth=camera.depth, serial=camera.serial, **overrides)


class CameraPublisher:
    """Encodes captured frames and publishes them on the camera's keys."""

    def __init__(self, bus: Bus, keys: Keys, camera: CameraConfig):
        self.bus, self.keys, self.camera = bus, keys, camera
        self.published = 0

    def publish_info(self, intr: Intrinsics, depth_scale_m: float) -> None:
        self.bus.publish(self.keys.camera("info"), CameraInfo(
            camera=self.camera.name, width=intr.width, height=intr.height, fx=intr.fx, fy=intr.fy,
            cx=intr.cx, cy=intr.cy, distortion_model=intr.distortion_model,
            distortion=intr.coeffs, depth_scale_m=depth_scale_m, t_wall_ns=time.time_ns()))

    def publish(self, frame: CapturedFrame) -> None:
        h, w = frame.color.shape[:2]
        common = dict(seq=frame.seq, camera=self.camera.name,
                      t_capture_mono_ns=frame.t_capture_mono_ns,
                      t_capture_wall_ns=frame.t_capture_wall_ns, width=w, height=h,
                      t_device_ms=frame.t_device_ms)
        color = encode_color(frame.color, self.camera.encoding, self.camera.jpeg_quality)
        self.bus.publish(self.keys.camera("color"),
                         Frame(encoding=self.camera.encoding, data=color, **common),
                         express=True, drop=True)
        if frame.depth is not None:
            self.bus.publish(self.keys.camera("depth"),
                             Frame(encoding="z16", data=encode_depth(frame.depth),
                                   depth_scale_m=frame.depth_scale_m, **common),
                             express=True, drop=True)
        self.published += 1


def make_body(camera_factory: Callable[[CameraConfig], RealSenseCamera]):
    """The worker body (see `agent.worker.run_worker`) around a camera built by the factory."""
    def body(ctx) -> None:
        camera = camera_factory(ctx.cfg.camera)
        with camera:
            pub = CameraPublisher(ctx.bus, ctx.keys, ctx.cfg.camera)
            pub.publish_info(camera.intrinsics, camera.depth_scale_m)
            camera.on_reconnect(lambda info: pub.publish_info(info.intrinsics, info.depth_scale_m))
            log.info("camera: %s %s (fw %s, USB %s) %dx%d@%d", camera.device.name,
                     camera.device.serial, camera.device.firmware, camera.device.usb_type or "?",
                     camera.config.width, camera.config.height, camera.config.fps)
            next_info = time.monotonic() + INFO_PERIOD_S
            while not ctx.stopping.is_set():
                try:
                    frame = camera.read(timeout_s=0.5)
                except (FrameTimeoutError, StaleFrameError) as e:
                    log.warning("camera: %s", e)
                    continue
                pub.publish(frame)
                ctx.ready()
                if time.monotonic() >= next_info:
                    pub.publish_info(camera.intrinsics, camera.depth_scale_m)
                    next_info = time.monotonic() + INFO_PERIOD_S
    return body


def _realsense(playback: str) -> Callable[[CameraConfig], RealSenseCamera]:
    def build(camera: CameraConfig) -> RealSenseCamera:
        cfg = realsense_config(camera, check_d455_modes=not playback)
        return RealSenseCamera(cfg, lambda: PipelineSource(cfg, playback=playback))
    return build


def main(argv: list[str] | None = None) -> int:
    from agent.config import ConfigError, load_config
    from agent.worker import run_worker, setup_logging

    setup_logging("camera")

    p = argparse.ArgumentParser(prog="python -m drivers.camera_worker", description=__doc__)
    p.add_argument("--config", required=True, help="the run config (YAML)")
    p.add_argument("--playback", default="", help="replay this .db3/.bag recording instead")
    args = p.parse_args(argv)
    try:  # a camera mode the D455 lacks is a config error (exit 2), not a crash to restart
        cam = load_config(args.config).camera
        realsense_config(cam, check_d455_modes=not args.playback)
    except ConfigError:
        pass  # run_worker reports it
    except ValueError as e:
        log.error("camera: bad config: camera: %s", e)
        return 2
    return run_worker("camera", args.config, make_body(_realsense(args.playback)))


if __name__ == "__main__":
    raise SystemExit(main())
