"""The rendered camera: color and depth of the fixed front camera, published latest-wins as
`Frame`s, and its D455-like intrinsics as `CameraInfo`. Renders on its own thread, from a copy
of the physics state taken under the lock, so physics never waits for the GPU or the CPU
rasteriser."""

from __future__ import annotations

import logging
import math
import threading
import time

import mujoco
import numpy as np

from agent.bus.keys import Keys
from agent.bus.messages import CameraInfo, Frame, now_ns
from agent.config import CameraConfig
from drivers import frame_codec

from .scene import CAMERA_FOVY_DEG, CAMERA_NAME
from .sim import TwinSim

log = logging.getLogger("sim_twin.camera")

INFO_PERIOD_S = 1.0
DEPTH_SCALE_M = 0.001


def intrinsics(width: int, height: int, fovy_deg: float = CAMERA_FOVY_DEG) -> tuple:
    """(fx, fy, cx, cy) px of the pinhole MuJoCo renders: square pixels, centred."""
    fy = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return fy, fy, width / 2, height / 2


def camera_info(cfg: CameraConfig) -> CameraInfo:
    fx, fy, cx, cy = intrinsics(cfg.width, cfg.height)
    return CameraInfo(camera=cfg.name, width=cfg.width, height=cfg.height, fx=fx, fy=fy, cx=cx,
                      cy=cy, distortion=(0.0,) * 5, depth_scale_m=DEPTH_SCALE_M,
                      t_wall_ns=time.time_ns())


def encode_color(rgb: np.ndarray, cfg: CameraConfig) -> tuple[str, bytes]:
    """The twin's frames are encoded as the camera driver's are (drivers/frame_codec.py)."""
    return cfg.encoding, frame_codec.encode_color(rgb, cfg.encoding, cfg.jpeg_quality)


def depth_mm(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(depth_m / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)


class Offscreen:
    """One render pass of a fixed camera, read back as color and depth together (the
    `mujoco.Renderer` class renders twice for that). Create and use it on one thread."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int, camera: str):
        self.model, self.width, self.height = model, width, height
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self.scene.flags[flag] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = model.camera(camera).id
        self._option = mujoco.MjvOption()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.zeros((height, width, 3), np.uint8)
        self._depth = np.zeros((height, width), np.float32)
        extent = model.stat.extent
        self._near, self._far = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def render(self, data: mujoco.MjData, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """(rgb uint8 HxWx3, depth m float32 HxW or None)."""
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self._viewport, self.scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._depth if depth else None, self._viewport,
                              self._context)
        rgb = np.flipud(self._rgb).copy()
        if not depth:
            return rgb, None
        near, far = self._near, self._far
        z = near / (1.0 - np.flipud(self._depth) * (1.0 - near / far))
        return rgb, z

    def close(self) -> None:
        self._context.free()
        self._gl.free()


class CameraRenderer:
    """Renders `sim` at `cfg.fps` and hands each (color, depth) pair to `publish`."""

    def __init__(self, sim: TwinSim, cfg: CameraConfig):
        self.sim, self.cfg = sim, cfg
        self.seq, self.frames, self.fps = 0, 0, 0.0
        self.render_ms = 0.0

    def run(self, stopping: threading.Event, publish) -> None:
        cfg = self.cfg
        offscreen = Offscreen(self.sim.model, cfg.width, cfg.height, CAMERA_NAME)
        data = mujoco.MjData(self.sim.model)
        period, next_at, window = 1.0 / cfg.fps, time.monotonic(), (time.monotonic(), 0)
        try:
            while not stopping.is_set():
                delay = next_at - time.monotonic()
                if delay > 0 and stopping.wait(delay):
                    break
                next_at = max(next_at + period, time.monotonic() - period)
                publish(*self.capture(offscreen, data))
                window = self._measure(window)
        finally:
            offscreen.close()

    def capture(self, offscreen: Offscreen, data: mujoco.MjData) -> tuple[Frame, Frame | None]:
        cfg = self.cfg
        t_sim_s = self.sim.copy_into(data)
        started = time.perf_counter()
        mujoco.mj_forward(self.sim.model, data)
        rgb, depth = offscreen.render(data, cfg.depth)
        self.render_ms = (time.perf_counter() - started) * 1e3
        # Stamped as a camera driver stamps a frame: when the image is on the host (the
        # render is the twin's exposure and readout; t_device_ms is the physics state's time).
        t_mono, t_wall = now_ns()
        self.seq += 1
        encoding, payload = encode_color(rgb, cfg)
        common = dict(seq=self.seq, camera=cfg.name, t_capture_mono_ns=t_mono,
                      t_capture_wall_ns=t_wall, width=cfg.width, height=cfg.height,
                      t_device_ms=t_sim_s * 1e3)
        color = Frame(encoding=encoding, data=payload, **common)
        depth_frame = None if depth is None else Frame(
            encoding="z16", data=depth_mm(depth).tobytes(), depth_scale_m=DEPTH_SCALE_M, **common)
        return color, depth_frame

    def _measure(self, window):
        self.frames += 1
        t0, f0 = window
        now = time.monotonic()
        if now - t0 >= 2.0:
            self.fps = (self.frames - f0) / (now - t0)
            return now, self.frames
        return window


def frame_publisher(bus, keys: Keys):
    """`publish(color, depth)` onto the bus, latest-wins."""
    def publish(color: Frame, depth: Frame | None) -> None:
        bus.publish(keys.camera("color"), color, express=True, drop=True)
        if depth is not None:
            bus.publish(keys.camera("depth"), depth, express=True, drop=True)
    return publish
