"""`ecot-agent devices` on a host with no camera, and the SDK-missing error path."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and libusb-1.0-0) not installed")

from agent.hardware.cli import main  # noqa: E402
from drivers.realsense_sdk import list_devices  # noqa: E402


def test_devices_with_no_camera(capsys):
    if list_devices():
        pytest.skip("a RealSense is plugged in here")
    assert main(["devices"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("no RealSense camera visible")
    assert main(["devices", "--json"]) == 1
    assert json.loads(capsys.readouterr().out) == []


@pytest.mark.hardware
def test_devices_lists_a_plugged_d455(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "D455" in out and "SERIAL" in out


@pytest.mark.hardware
def test_a_real_d455_streams_aligned_depth_at_30_fps():
    import time

    from drivers.realsense import RealSenseCamera, RealSenseConfig

    with RealSenseCamera(RealSenseConfig()) as cam:
        assert cam.device.usb_type.startswith("3"), "the D455 needs USB 3 for 640x480 at 30 fps"
        t0, frames = time.monotonic(), [cam.read(timeout_s=1.0) for _ in range(60)]
        fps = (len(frames) - 1) / (time.monotonic() - t0)
        assert fps > 25
        f = frames[-1]
        assert f.timestamp_domain == "hardware_clock"
        assert f.depth.shape == (480, 640) and 0 < f.depth_scale_m <= 0.001
        assert cam.read_latest(max_age_s=0.1).seq >= f.seq
