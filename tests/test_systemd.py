"""systemd integration: the notify client against real unix datagram sockets, the units
(rendered, checked, `systemd-analyze verify` where present) and `install-service`."""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from agent.hardware import cli
from agent.hardware.sdnotify import Notifier, watchdog_interval_s
from agent.hardware.systemd import UnitParams, render_units

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="ecot-agent")
    cli.add_commands(parser.add_subparsers())
    args = parser.parse_args(list(argv))
    return args.func(args)


def receiver(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + address[1:] if address.startswith("@") else address)
    s.settimeout(2.0)
    return s


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_notify_datagrams(tmp_path, abstract):
    address = f"@ecot-test-{uuid.uuid4().hex}" if abstract else str(tmp_path / "notify.sock")
    with receiver(address) as sock, Notifier.from_env({"NOTIFY_SOCKET": address}) as n:
        assert n.enabled
        assert n.status("preflight: 3/7")
        assert n.ready("preflight passed")
        assert n.watchdog()
        assert n.stopping("SIGTERM")
        got = [sock.recv(4096).decode() for _ in range(4)]
    assert got == ["STATUS=preflight: 3/7", "READY=1\nSTATUS=preflight passed", "WATCHDOG=1",
                   "STOPPING=1\nSTATUS=SIGTERM"]


def test_without_systemd_every_call_is_a_no_op():
    n = Notifier.from_env({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and n.watchdog_pinger() is None


def test_watchdog_interval_and_pinger(tmp_path):
    pid = str(os.getpid())
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": pid}) == 10.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == 10.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({}) is None and watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    address = str(tmp_path / "wd.sock")
    with receiver(address) as sock:
        n = Notifier.from_env({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "4000000",
                               "WATCHDOG_PID": pid})
        pinger = n.watchdog_pinger()
        assert pinger.period_s == 2.0  # half the interval, as sd_watchdog_enabled(3) advises
        sent = [pinger.maybe_ping(now=t) for t in (100.0, 100.5, 101.9, 102.0, 103.0, 104.1)]
        assert sent == [True, False, False, True, False, True]
        assert [sock.recv(64) for _ in range(3)] == [b"WATCHDOG=1"] * 3
        n.close()


def _directives(text: str) -> dict[str, str]:
    return dict(m.groups() for m in re.finditer(r"^(\w+)=(.*)$", text, re.M))


@pytest.mark.parametrize("user", [False, True], ids=["system", "user"])
def test_units_have_the_service_contract(user):
    units = render_units(UnitParams(config=str(ROOT / "configs/real.yaml"), user="root"), user)
    d = _directives(units["ecot-agent.service"])
    assert d["Type"] == "notify" and d["NotifyAccess"] == "main"
    assert d["Restart"] == "on-failure" and float(d["RestartSec"]) >= 5
    assert int(d["WatchdogSec"]) > 0 and d["KillMode"] == "mixed"
    assert int(d["StartLimitBurst"]) >= 1 and int(d["StartLimitIntervalSec"]) > 0
    assert int(d["TimeoutStopSec"]) > 0
    assert d["ExecStart"] == f"{sys.executable} -m agent.cli run --config {ROOT}/configs/real.yaml"
    assert ("User" in d) != user
    assert "DISARMED" in units["ecot-agent.service"]  # the restart contract is stated


@pytest.mark.skipif(not shutil.which("systemd-analyze"), reason="systemd-analyze not installed")
def test_units_pass_systemd_analyze_verify(tmp_path):
    router = ROOT / "configs/zenoh/robot-pc-router.json5"
    units = render_units(UnitParams(config=str(ROOT / "configs/real.yaml"), user="root",
                                    zenoh_config=str(router)))
    for name, text in units.items():
        (tmp_path / name).write_text(text)
    out = subprocess.run(["systemd-analyze", "verify", *[str(tmp_path / n) for n in units]],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    problems = [line for line in out.stderr.splitlines()
                if str(tmp_path) in line and "ecot" in line]
    assert not problems, out.stderr


def test_install_service_writes_units(tmp_path, capsys):
    dest = tmp_path / "units"
    router = ROOT / "configs/zenoh/robot-pc-router.json5"
    assert run_cli("install-service", "--config", str(ROOT / "configs/real.yaml"), "--dest",
                   str(dest), "--router", str(router)) == 0
    assert sorted(p.name for p in dest.iterdir()) == ["ecot-agent.service",
                                                      "ecot-zenoh-router.service"]
    assert "daemon-reload" in capsys.readouterr().out
    assert run_cli("install-service", "--user", "--config", str(ROOT / "configs/sim.yaml"),
                   "--dest", str(tmp_path / "user")) == 0
    assert "WantedBy=default.target" in (tmp_path / "user/ecot-agent.service").read_text()


def test_install_service_refuses_a_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mode: real\ncamra: {}\n")
    with pytest.raises(SystemExit) as e:
        run_cli("install-service", "--config", str(bad), "--dest", str(tmp_path))
    assert e.value.code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera" in err[0]
    assert not list(tmp_path.glob("*.service"))
