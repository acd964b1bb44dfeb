"""The D455 driver against the real pyrealsense2, with no camera: an `rs.software_device`
(depth + color sensors) -> `rs.syncer` -> `rs.align`, and a `.db3` recording played back
through `rs.pipeline` (`rs.config.enable_device_from_file`)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and libusb-1.0-0) not installed")

from drivers.errors import (DeviceAlreadyConnectedError, DeviceNotConnectedError,  # noqa: E402
                            DeviceNotFoundError, FrameTimeoutError, StaleFrameError)
from drivers.realsense import RealSenseCamera, RealSenseConfig  # noqa: E402
from drivers.realsense_sdk import PipelineSource  # noqa: E402
from drivers.realsense_software import SoftwareSource, gradient_scene  # noqa: E402

FAST = dict(warmup_s=0.1, frame_timeout_s=0.3, reconnect_backoff_s=0.05,
            reconnect_backoff_max_s=0.2)


def software_camera(cfg: RealSenseConfig, scene=None, **source_kw) -> RealSenseCamera:
    scene = scene or gradient_scene(cfg.width, cfg.height)
    return RealSenseCamera(cfg, lambda: SoftwareSource(cfg, scene, **source_kw))


def test_color_and_aligned_depth_with_units_and_hardware_timestamps():
    cfg = RealSenseConfig(**FAST)  # the D455 defaults: 640x480 at 30 fps
    assert (cfg.width, cfg.height, cfg.fps) == (640, 480, 30)
    with software_camera(cfg, gradient_scene(640, 480, depth_mm=8000), depth_units_m=1e-4) as cam:
        assert cam.depth_scale_m == pytest.approx(1e-4)
        frames = [cam.read(timeout_s=1.0) for _ in range(10)]
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + 10))  # each read is a new frame, in order
    f = frames[-1]
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.uint16
    assert f.depth_scale_m == pytest.approx(1e-4)  # units travel with the frame
    assert f.depth[240, 320] * f.depth_scale_m == pytest.approx(0.8, abs=1e-3)
    assert f.timestamp_domain == "hardware_clock"
    # The device's clock, not the host's: frame n of a 30 fps device at t0 + n * 33.3 ms.
    assert f.t_device_ms == pytest.approx(1e9 + f.frame_number * 1000 / 30, abs=0.01)
    assert np.diff([x.t_device_ms for x in frames]) == pytest.approx(1000 / 30, abs=0.01)
    assert frames[0].t_capture_mono_ns < f.t_capture_mono_ns


def test_depth_is_aligned_to_color_with_the_extrinsics():
    w, h, z_mm, baseline = 640, 480, 1000, 0.05
    cfg = RealSenseConfig(**FAST)
    depth = np.zeros((h, w), np.uint16)
    depth[200:280, 300:340] = z_mm  # a box 1 m away, seen by the depth camera only there
    scene = lambda i: (np.zeros((h, w, 3), np.uint8), depth)  # noqa: E731
    src_kw = dict(baseline_m=baseline)
    with software_camera(cfg, scene, **src_kw) as cam:
        color_i = cam.intrinsics
        f = cam.read(timeout_s=1.0)
    depth_i = SoftwareSource(cfg, scene).intrinsics[1]
    cols = np.nonzero((f.depth > 0).any(axis=0))[0]
    rows = np.nonzero((f.depth > 0).any(axis=1))[0]
    # Deproject the box's centre with the depth intrinsics, move it by the extrinsics
    # (-baseline in x), project it with the color intrinsics.
    x_m = (319.5 - depth_i.cx) / depth_i.fx * 1.0 - baseline
    y_m = (239.5 - depth_i.cy) / depth_i.fy * 1.0
    u = color_i.fx * x_m + color_i.cx
    v = color_i.fy * y_m + color_i.cy
    assert (cols.min() + cols.max()) / 2 == pytest.approx(u, abs=2.0)
    assert (rows.min() + rows.max()) / 2 == pytest.approx(v, abs=2.0)
    width_px = cols.max() - cols.min() + 1
    assert width_px == pytest.approx(40 * color_i.fx / depth_i.fx, abs=3)  # scaled by fx ratio
    assert set(np.unique(f.depth)) == {0, z_mm}


def test_lifecycle_errors():
    cfg = RealSenseConfig(**FAST)
    cam = software_camera(cfg)
    with pytest.raises(DeviceNotConnectedError):
        cam.read_latest(max_age_s=1.0)
    with pytest.raises(DeviceNotConnectedError):
        _ = cam.intrinsics
    cam.connect()
    try:
        with pytest.raises(DeviceAlreadyConnectedError):
            cam.connect()
        assert cam.read_latest(max_age_s=1.0).color.shape == (480, 640, 3)
    finally:
        cam.close()
    cam.close()  # idempotent
    assert not cam.is_connected
    with pytest.raises(DeviceNotConnectedError):
        cam.read(timeout_s=0.1)


def test_a_stale_frame_is_an_error_never_reused():
    cfg = RealSenseConfig(**{**FAST, "frame_timeout_s": 5.0})
    live = threading.Event()
    live.set()
    base = gradient_scene(640, 480)
    scene = lambda i: base(i) if live.is_set() else None  # noqa: E731
    with software_camera(cfg, scene) as cam:
        fresh = cam.read_latest(max_age_s=0.5)
        live.clear()  # frames stop arriving
        time.sleep(0.3)
        with pytest.raises(StaleFrameError, match="ms old"):
            cam.read_latest(max_age_s=0.15)
        last = cam.read_latest(max_age_s=10.0)  # still there for a caller who allows it
        assert last.seq >= fresh.seq
        with pytest.raises(StaleFrameError, match="skipped"):  # unread, but too old
            cam.read(timeout_s=0.2, max_age_s=0.15)
        with pytest.raises(FrameTimeoutError):  # and not handed out again
            cam.read(timeout_s=0.2, max_age_s=10.0)


def test_reconnects_with_backoff_after_a_usb_drop():
    cfg = RealSenseConfig(**FAST)
    plugged = threading.Event()
    plugged.set()
    base = gradient_scene(640, 480)
    opened = []

    def factory():
        if not plugged.is_set():  # re-enumeration fails while the cable is out
            raise DeviceNotFoundError("no RealSense camera visible")
        opened.append(time.monotonic())
        return SoftwareSource(cfg, lambda i: base(i) if plugged.is_set() else None)

    with RealSenseCamera(cfg, factory) as cam:
        before = cam.read(timeout_s=1.0)
        plugged.clear()
        deadline = time.monotonic() + 3.0
        while cam.stats.failed_attempts < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert cam.stats.state == "reconnecting"
        with pytest.raises(StaleFrameError):
            cam.read_latest(max_age_s=0.2)
        plugged.set()
        after = cam.read(timeout_s=3.0)
        assert after.seq > before.seq  # the sequence goes on across the reconnection
        assert cam.stats.reconnects == 1 and cam.stats.state == "streaming"
        assert cam.stats.failed_attempts >= 2
        assert len(opened) == 2


def test_select_by_serial_number_names_the_visible_ones():
    cfg = RealSenseConfig(serial="000000000042")
    # The host has no camera: the error says so and how to look.
    with pytest.raises(DeviceNotFoundError, match="000000000042.*ecot-agent devices"):
        PipelineSource(cfg).start()


def test_record_to_db3_and_play_back_through_a_pipeline(tmp_path):
    cfg = RealSenseConfig(width=424, height=240, fps=30, **FAST)
    path = str(tmp_path / "d455.db3")
    src = SoftwareSource(cfg, gradient_scene(424, 240, depth_mm=1234), serial="123456789012",
                         record=path)  # paced: playback follows the recording's clock
    src.start()
    for _ in range(20):
        src.wait(1.0)
    src.stop()
    recorded_intr = src.intrinsics[0]

    cam = RealSenseCamera(cfg, lambda: PipelineSource(cfg, playback=path))
    with cam:
        assert cam.device.serial == "123456789012"
        assert cam.intrinsics.fx == pytest.approx(recorded_intr.fx)
        assert cam.intrinsics.cx == pytest.approx(recorded_intr.cx)
        assert cam.depth_scale_m == pytest.approx(0.001)
        frame = cam.read(timeout_s=2.0)
    assert frame.color.shape == (240, 424, 3)
    assert frame.depth[120, 212] == 1234
    assert frame.t_device_ms == pytest.approx(1e9 + frame.frame_number * 1000 / 30, abs=0.5)


def test_config_checks_say_what_to_do():
    with pytest.raises(ValueError, match="640x480 is the usual choice"):
        RealSenseConfig(width=641)
    with pytest.raises(ValueError, match="use 30"):
        RealSenseConfig(fps=25)
    RealSenseConfig(width=320, height=200, fps=25, check_d455_modes=False)
