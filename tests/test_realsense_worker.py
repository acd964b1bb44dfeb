"""The camera worker on a real Zenoh bus (loopback): frames from the software device, and
`python -m drivers.camera_worker --playback FILE.db3` as the supervisor would run it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and libusb-1.0-0) not installed")

from agent.bus.keys import Keys  # noqa: E402
from agent.bus.messages import CameraInfo, Frame  # noqa: E402
from agent.bus.session import Bus, open_session  # noqa: E402
from agent.config import BusConfig, CameraConfig, load_config  # noqa: E402
from agent.worker import WorkerContext  # noqa: E402
from drivers.camera_worker import make_body, realsense_config  # noqa: E402
from drivers.frame_codec import decode_color, decode_depth  # noqa: E402
from drivers.realsense import RealSenseCamera  # noqa: E402
from drivers.realsense_software import SoftwareSource, gradient_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Collector:
    def __init__(self, bus: Bus, keys: Keys):
        self.frames = {"color": [], "depth": []}
        self.infos = []
        self.cv = threading.Condition()
        for stream in ("color", "depth"):
            bus.subscribe(keys.camera(stream), Frame, self._on(stream))
        bus.subscribe(keys.camera("info"), CameraInfo, lambda m, k: self._add(self.infos, m))

    def _on(self, stream):
        return lambda m, k: self._add(self.frames[stream], m)

    def _add(self, where, m):
        with self.cv:
            where.append(m)
            self.cv.notify_all()

    def wait(self, n_frames: int, timeout_s: float) -> bool:
        with self.cv:
            return self.cv.wait_for(lambda: len(self.frames["depth"]) >= n_frames and self.infos,
                                    timeout_s)


def test_worker_publishes_color_depth_and_info(tmp_path):
    port = free_port()
    bus_cfg = BusConfig(anchor=f"tcp/127.0.0.1:{port}")
    cfg = load_config(ROOT / "configs" / "sim.yaml")  # any valid run config; the camera is ours
    keys = Keys(cfg.robot, cfg.camera.name)

    def factory(cam_cfg):
        rcfg = realsense_config(cam_cfg, warmup_s=0.1)
        return RealSenseCamera(rcfg, lambda: SoftwareSource(rcfg, gradient_scene(640, 480, 900)))

    from agent.config import replace
    cfg = replace(cfg, camera=replace(cfg.camera, fps=30, jpeg_quality=80))
    with open_session(bus_cfg, listen_anchor=True) as anchor, open_session(bus_cfg) as s:
        sink, bus = Bus(anchor), Bus(s)
        got = Collector(sink, keys)
        ctx = WorkerContext("camera", cfg, keys, bus)
        worker = threading.Thread(target=make_body(factory), args=(ctx,))
        t0 = time.monotonic()
        worker.start()
        try:
            assert got.wait(15, timeout_s=10.0), "no frames on the bus"
            elapsed = time.monotonic() - t0
        finally:
            ctx.stopping.set()
            worker.join(5.0)
            bus.close()
            sink.close()
    assert not worker.is_alive()
    color, depth, info = got.frames["color"][-1], got.frames["depth"][-1], got.infos[0]
    assert color.encoding == "jpeg" and color.width == 640 and color.height == 480
    rgb = decode_color(color.data, color.encoding, color.width, color.height)
    assert rgb.shape == (480, 640, 3)
    assert depth.encoding == "z16" and depth.depth_scale_m == pytest.approx(0.001)
    assert decode_depth(depth.data, 640, 480)[240, 320] == 900
    assert color.seq == depth.seq or abs(color.seq - depth.seq) <= 1
    assert color.t_device_ms > 1e9 - 1  # the device's hardware clock rides along
    assert info.fx > 0 and info.width == 640 and info.distortion_model == "plumb_bob"
    assert info.depth_scale_m == pytest.approx(0.001)
    seqs = [f.seq for f in got.frames["color"]]
    assert seqs == sorted(seqs)
    assert len(got.frames["color"]) / elapsed > 5  # a 30 fps source, minus start-up


def test_worker_entry_point_plays_back_a_recording(tmp_path):
    from agent.config import replace

    path = tmp_path / "rec.db3"
    rcfg = realsense_config(CameraConfig(driver="realsense", width=424, height=240, fps=30),
                            warmup_s=0.0)
    src = SoftwareSource(rcfg, gradient_scene(424, 240, 700), serial="987654321098",
                         record=str(path))
    src.start()
    for _ in range(45):
        src.wait(1.0)
    src.stop()
    port = free_port()
    cfg_path = tmp_path / "real.yaml"
    cfg_path.write_text((ROOT / "configs" / "real.yaml").read_text()
                        .replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{port}")
                        .replace("width: 640", "width: 424").replace("height: 480", "height: 240"))
    cfg = load_config(cfg_path)
    assert cfg.mode == "real" and cfg.camera.width == 424
    keys = Keys(cfg.robot, cfg.camera.name)
    with open_session(replace(cfg.bus, connect=()), listen_anchor=True) as anchor:
        sink = Bus(anchor)
        got = Collector(sink, keys)
        proc = subprocess.Popen([sys.executable, "-m", "drivers.camera_worker", "--config",
                                 str(cfg_path), "--playback", str(path)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            ok = got.wait(10, timeout_s=20.0)
        finally:
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=15)
        sink.close()
    assert ok, out.decode()[-2000:]
    assert proc.returncode == 0, out.decode()[-2000:]
    assert got.frames["depth"][-1].width == 424
    assert decode_depth(got.frames["depth"][-1].data, 424, 240)[120, 212] == 700
    assert "987654321098" in out.decode()


def test_worker_exits_2_on_a_mode_the_d455_lacks(tmp_path):
    cfg_path = tmp_path / "real.yaml"
    cfg_path.write_text((ROOT / "configs" / "real.yaml").read_text().replace("fps: 30", "fps: 25"))
    proc = subprocess.run([sys.executable, "-m", "drivers.camera_worker", "--config",
                           str(cfg_path)], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2
    assert "the D455 streams color and depth at 5, 15, 30, 60 fps; use 30" in proc.stderr


def test_drivers_and_hardware_import_without_torch():
    code = ("import sys; import drivers.realsense, drivers.camera_worker, drivers.realsense_software;"
            " import agent.hardware.cli, agent.hardware.preflight, agent.hardware.sdnotify;"
            " assert 'torch' not in sys.modules, 'torch imported'")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr
