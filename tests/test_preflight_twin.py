"""Preflight against the MuJoCo twin (`python -m sim_twin.serve` as a subprocess): all items
pass; a held lease fails its item; with the twin stopped, the arm and camera items fail."""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.bus.keys import Keys
from agent.bus.session import open_session
from agent.config import load_config
from agent.hardware import cli
from agent.hardware.preflight import all_passed, format_results, run_preflight

ROOT = Path(__file__).resolve().parents[1]

if importlib.util.find_spec("sim_twin.serve") is None or importlib.util.find_spec("mujoco") is None:
    pytest.skip("the twin (sim_twin.serve, mujoco) is not available yet", allow_module_level=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("twin")
    cfg_path = tmp / "sim.yaml"
    cfg_path.write_text((ROOT / "configs/sim.yaml").read_text()
                        .replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{free_port()}")
                        .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_port()}")
                        .replace("dir: runs", f"dir: {tmp / 'runs'}")
                        .replace("  name: panda\n", "  name: panda\n  connect_timeout_s: 1.0\n")
                        # A smaller image renders faster on a loaded 2-core CI machine.
                        .replace("width: 640", "width: 320").replace("height: 480", "height: 240"))
    cfg = load_config(cfg_path)
    assert cfg.arm.connect_timeout_s == 1.0
    anchor = open_session(cfg.bus, listen_anchor=True)  # the supervisor's, as in a run
    proc = subprocess.Popen([sys.executable, "-m", "sim_twin.serve", "--config", str(cfg_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    health = Keys(cfg.robot).health("twin")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if any(r.ok for r in anchor.liveliness().get(health, timeout=1.0)):
            break
        time.sleep(0.3)
    else:
        proc.kill()
        out = proc.communicate()[0].decode()[-2000:]
        anchor.close()
        pytest.fail(f"the twin did not come up: {out}")
    frames = []  # wait for the first rendered frames
    sub = anchor.declare_subscriber(Keys(cfg.robot, cfg.camera.name).camera("color"),
                                    lambda sample: frames.append(1))
    while len(frames) < 5 and time.monotonic() < deadline:
        time.sleep(0.1)
    sub.undeclare()
    yield dict(cfg=cfg, cfg_path=cfg_path, anchor=anchor, proc=proc)
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    anchor.close()


def stop(proc) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_preflight_passes_against_the_twin_then_fails_when_it_stops(twin, capsys):
    cfg, anchor = twin["cfg"], twin["anchor"]
    results = run_preflight(cfg, session=anchor, min_free_bytes=1 << 26)
    assert all_passed(results), format_results(results)
    by_name = {r.name: r for r in results}
    assert by_name["arm: lease free"].status == "PASS"
    assert by_name["arm: robot idle, no errors"].status == "PASS"
    model = by_name["model: checkpoint and unnorm_key"]  # sim.yaml's policy: the shipped twin-v4
    assert model.status == "PASS" and model.detail.startswith("twin-v4 (ecot-twin"), model.detail

    # A client holding the lease fails that item, and only that one of the arm's.
    import franka_node
    with franka_node.Node(cfg.arm.endpoint) as node:
        arm = node.arm(cfg.arm.name)
        arm.acquire()
        held = {r.name: r for r in run_preflight(cfg, session=anchor, skip=["camera", "disk"])}
        arm.release()
    assert held["arm: node reachable"].ok
    assert not held["arm: lease free"].ok and "holds the arm" in held["arm: lease free"].detail

    # The CLI, with its own session on the bus, as an operator would run it.
    parser = argparse.ArgumentParser(prog="ecot-agent")
    cli.add_commands(parser.add_subparsers())
    args = parser.parse_args(["preflight", "--config", str(twin["cfg_path"]), "--skip", "disk"])
    assert args.func(args) == 0, capsys.readouterr().out
    assert "preflight: all passed" in capsys.readouterr().out

    stop(twin["proc"])
    results = {r.name: r for r in run_preflight(cfg, session=anchor, skip=["disk"],
                                                camera_window_s=1.0)}
    reach = results["arm: node reachable"]
    assert not reach.ok and "no state from franka/panda/state" in reach.detail
    camera = results[f"camera: streaming at {cfg.camera.fps} fps"]
    assert not camera.ok and "nobody is publishing" in camera.detail
    args = parser.parse_args(["preflight", "--config", str(twin["cfg_path"]), "--skip", "disk",
                              "--camera-window", "0.5"])
    assert args.func(args) == 1
    assert "[FAIL] arm: node reachable" in capsys.readouterr().out
