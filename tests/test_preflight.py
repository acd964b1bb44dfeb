"""Preflight items one by one (loopback bus, no robot), and the CLI's exit codes."""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import threading
import time
from pathlib import Path

import pytest

from agent.bus.keys import Keys
from agent.bus.messages import Frame
from agent.bus.session import Bus, open_session
from agent.config import load_config, replace
from agent.hardware import cli
from agent.hardware.checks import (arm_checks, camera_rate, disk_check, gpu_check, model_check,
                                   model_files_check)
from agent.hardware.preflight import format_results, run_preflight

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config(tmp_path, name="sim.yaml", **sections):
    """A run config with loopback ports nobody uses."""
    cfg = load_config(ROOT / "configs" / name)
    cfg = replace(cfg, bus=replace(cfg.bus, anchor=f"tcp/127.0.0.1:{free_port()}"),
                  arm=replace(cfg.arm, endpoint=f"tcp/127.0.0.1:{free_port()}",
                              connect_timeout_s=0.5),
                  logger=replace(cfg.logger, dir=str(tmp_path / "runs")))
    for section, values in sections.items():
        cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
    return cfg


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="ecot-agent")
    cli.add_commands(parser.add_subparsers())
    args = parser.parse_args(list(argv))
    return args.func(args)


def test_unreachable_node_fails_clearly(tmp_path):
    cfg = config(tmp_path)
    results = arm_checks(cfg)
    assert [r.status for r in results] == ["FAIL", "SKIP", "SKIP"]
    assert f"no state from franka/panda/state at {cfg.arm.endpoint}" in results[0].detail
    assert "twin" in results[0].detail


def publish_frames(bus: Bus, keys: Keys, fps: float, stop: threading.Event, size=(640, 480)):
    seq = 0
    while not stop.wait(1.0 / fps):
        now = time.monotonic_ns()
        bus.publish(keys.camera("color"), Frame(seq, "front", now, time.time_ns(), *size, "jpeg",
                                                b"\xff\xd8"), express=True, drop=True)
        seq += 1


@pytest.mark.parametrize("fps,ok", [(None, False), (30, True), (8, False)],
                         ids=["nobody", "at-rate", "too-slow"])
def test_camera_rate_on_the_bus(tmp_path, fps, ok):
    cfg = config(tmp_path, "real.yaml")  # 30 fps, 80 % needed
    keys = Keys(cfg.robot, cfg.camera.name)
    with open_session(cfg.bus, listen_anchor=True) as anchor, open_session(cfg.bus) as pub_s:
        stop = threading.Event()
        pub = Bus(pub_s)
        t = threading.Thread(target=publish_frames, args=(pub, keys, fps, stop)) if fps else None
        if t:
            t.start()
        try:
            time.sleep(0.3)
            result = camera_rate(cfg, anchor, window_s=1.5)
        finally:
            stop.set()
            if t:
                t.join()
            pub.close()
    assert result.ok == ok, result.detail
    if fps is None:
        assert "nobody is publishing on ecot/panda1/camera/front/color" in result.detail
        assert "camera worker" in result.detail
    elif not ok:
        assert "under 80% of 30" in result.detail


def test_wrong_frame_size_fails(tmp_path):
    cfg = config(tmp_path, "real.yaml")
    keys = Keys(cfg.robot, cfg.camera.name)
    with open_session(cfg.bus, listen_anchor=True) as anchor, open_session(cfg.bus) as pub_s:
        stop, pub = threading.Event(), Bus(pub_s)
        t = threading.Thread(target=publish_frames, args=(pub, keys, 30, stop, (424, 240)))
        t.start()
        try:
            time.sleep(0.3)
            result = camera_rate(cfg, anchor, window_s=1.0)
        finally:
            stop.set()
            t.join()
            pub.close()
    assert not result.ok and "(424, 240)" in result.detail


def checkpoint(tmp_path, stats):
    ckpt = tmp_path / "ecot-openvla-7b-bridge"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"architectures": ["OpenVLAForActionPrediction"]}))
    (ckpt / "model-00001-of-00003.safetensors").write_bytes(b"")
    (ckpt / "dataset_statistics.json").write_text(json.dumps(stats))
    return ckpt


STATS = {"bridge_orig": {"action": {"q01": [-0.03] * 7, "q99": [0.03] * 7}},
         "fractal": {"action": {"q01": [-0.1] * 7, "q99": [0.1] * 7}}}


def test_model_files_and_unnorm_key(tmp_path):
    ckpt = checkpoint(tmp_path, STATS)
    real = config(tmp_path, "real.yaml", policy={"model": str(ckpt)})
    assert real.policy.unnorm_key == "bridge_orig"
    r = model_files_check(real)
    assert r.ok and "bridge_orig" in r.detail, r.detail
    r = model_files_check(replace(real, policy=replace(real.policy, unnorm_key="libero")))
    assert not r.ok and "choose one of ['bridge_orig', 'fractal']" in r.detail
    r = model_files_check(replace(real, policy=replace(real.policy, unnorm_key="")))
    assert not r.ok and "set policy.unnorm_key" in r.detail
    r = model_files_check(replace(real, policy=replace(real.policy, model=str(tmp_path / "no"))))
    assert not r.ok and "no such directory" in r.detail
    expert = model_check(config(tmp_path, policy={"kind": "expert"}))
    assert expert.skipped and expert.detail == "expert policy"


def test_model_names_twin_and_tiny(tmp_path, monkeypatch):
    """`twin` is checked where it points (the shipped twin-v4, or $ECOT_TWIN_CHECKPOINT);
    `tiny` is made on first use, so there is nothing to check."""
    sim = config(tmp_path)
    assert sim.policy.kind == "reasoner" and sim.policy.model == "twin"  # sim.yaml's default
    r = model_files_check(sim)
    assert r.ok and r.detail.startswith("twin-v4 (ecot-twin"), r.detail
    monkeypatch.setenv("ECOT_TWIN_CHECKPOINT", str(tmp_path / "elsewhere"))
    r = model_files_check(sim)
    assert not r.ok and "no such directory" in r.detail
    tiny = model_files_check(replace(sim, policy=replace(sim.policy, model="tiny")))
    assert tiny.skipped and "made locally on first use" in tiny.detail


def test_gpu_check(tmp_path):
    cpu = config(tmp_path)
    assert gpu_check(cpu).skipped
    cuda = gpu_check(config(tmp_path, "real.yaml"))
    has_gpu = bool(shutil.which("nvidia-smi")) or Path("/proc/driver/nvidia/gpus").is_dir()
    assert cuda.ok == has_gpu or cuda.ok, cuda.detail
    if not has_gpu:
        assert "no NVIDIA GPU" in cuda.detail


def test_disk_check(tmp_path):
    cfg = config(tmp_path)
    assert disk_check(cfg, min_free_bytes=1 << 20).ok
    r = disk_check(cfg, min_free_bytes=1 << 60)
    assert not r.ok and "delete old runs" in r.detail


def test_run_preflight_lists_every_item_and_rejects_unknown_groups(tmp_path):
    cfg = config(tmp_path, "real.yaml")
    results = run_preflight(cfg, skip=["camera", "disk"])
    names = [r.name for r in results]
    assert names[:3] == ["arm: node reachable", "arm: lease free", "arm: robot idle, no errors"]
    assert "model: checkpoint and unnorm_key" in names and not results[0].ok
    assert "preflight: " in format_results(results)
    with pytest.raises(ValueError, match="unknown preflight groups"):
        run_preflight(cfg, skip=["camra"])


def test_cli_exit_codes(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mode: real\narm: {endpoint: nowhere}\n")
    with pytest.raises(SystemExit) as e:
        run_cli("preflight", "--config", str(bad))
    assert e.value.code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "arm.endpoint" in err[0]
    with pytest.raises(SystemExit):
        run_cli("preflight", "--config", str(ROOT / "configs/sim.yaml"), "--skip", "gpus")
    assert "not a check group" in capsys.readouterr().err
