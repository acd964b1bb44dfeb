"""The logger as a real worker process over real Zenoh on loopback: an episode end to end,
and `kill -9` mid-episode followed by `review recover`."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from agent.bus.keys import Keys
from agent.bus.session import Bus, open_session
from agent.config import load_config
from agent.logger.synthetic import SyntheticRun
from agent.review.reader import is_indexed, messages
from agent.review.recover import recover

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(tmp_path: Path) -> Path:
    cfg = {"robot": f"log{os.getpid()}x{free_port()}",
           "bus": {"anchor": f"tcp/127.0.0.1:{free_port()}"},
           "arm": {"endpoint": f"tcp/127.0.0.1:{free_port()}"},
           "logger": {"dir": str(tmp_path / "runs")}}
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


class LoggerProcess:
    """An anchor session (the supervisor's role) and `python -m agent.logger` beside it."""

    def __init__(self, tmp_path: Path):
        self.config = write_config(tmp_path)
        self.cfg = load_config(self.config)
        self.keys = Keys(self.cfg.robot)
        self.session = open_session(self.cfg.bus, listen_anchor=True)
        self.bus = Bus(self.session)
        self.log = open(tmp_path / "logger.log", "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "agent.logger", "--config",
                                      str(self.config)], cwd=ROOT, stdout=self.log,
                                     stderr=subprocess.STDOUT)
        self.wait_ready()

    def wait_ready(self, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.output()
            if list(self.session.liveliness().get(self.keys.health("logger"), timeout=0.5)):
                time.sleep(0.3)  # its subscriber reaches this session's routing table
                return
        raise AssertionError("the logger never declared its health token\n" + self.output())

    def publish(self, key, msg) -> None:
        self.bus.publish(key, msg)

    def output(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text(errors="replace")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(15)
        self.bus.close()
        self.session.close()
        self.log.close()


@pytest.fixture
def logger(tmp_path):
    lp = LoggerProcess(tmp_path)
    yield lp
    lp.close()


def wait_for(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_episode_over_zenoh_is_recorded_and_readable(logger, tmp_path):
    run = SyntheticRun(logger.keys, width=320, height=240)
    logger.publish(*run.camera_info())
    logger.publish(*run.frame())  # outside an episode: not written
    path = tmp_path / "runs" / "r1" / "ep-000.mcap"
    logger.publish(*run.episode("start", mcap=str(path)))
    assert wait_for(path.exists, 5.0), logger.output()
    n = 30
    for i in range(n):
        logger.publish(*run.frame())
        if i % 3 == 0:
            a, t = run.action_and_trace()
            logger.publish(*a)
            logger.publish(*t)
        logger.publish(*run.command(clamp=i % 10 == 0))
        logger.publish(*run.status())
        time.sleep(0.01)
    logger.session.put(logger.keys.action, b"not msgpack")  # counted, never a crash
    logger.publish(*run.safety("workspace"))
    logger.publish(*run.episode("end", success=True))
    assert wait_for(lambda: is_indexed(path), 10.0), logger.output()
    root = f"/{logger.keys.root}"
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        c = {ch.topic: s.statistics.channel_message_counts.get(ch.id, 0)
             for ch in s.channels.values()}
        md = {r.name: r.metadata for r in reader.iter_metadata()}
    assert c[f"{root}/camera/front/color"] == n
    assert c[f"{root}/policy/action"] == 10 and c[f"{root}/executor/command"] == n
    assert c[f"{root}/safety/event"] == 1 and c[f"{root}/camera/front/info"] == 1
    assert md["outcome"]["success"] == "True"
    assert json.loads(md["logger"]["malformed"]) == {logger.keys.action: 1}
    assert json.loads(md["logger"]["drops"]) == {}
    assert json.loads(md["config"]["json"])["robot"] == logger.cfg.robot
    assert len(md["git"]["revision"]) in (40, 7) or md["git"]["revision"] == "unknown"
    assert logger.proc.poll() is None
    logger.proc.send_signal(signal.SIGTERM)
    assert logger.proc.wait(15) == 0, logger.output()


def test_kill_9_mid_episode_then_recover_keeps_every_complete_chunk(logger, tmp_path):
    run = SyntheticRun(logger.keys)
    path = tmp_path / "runs" / "ep-kill.mcap"
    logger.publish(*run.episode("start", mcap=str(path)))
    assert wait_for(path.exists, 5.0), logger.output()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3.0:  # 30 fps, 640x480 JPEG; the logger flushes every 1 s
        logger.publish(*run.frame())
        if run.frame_seq % 6 == 0:
            a, t = run.action_and_trace()
            logger.publish(*a)
            logger.publish(*t)
        logger.publish(*run.command())
        time.sleep(1 / 30)
    published = run.frame_seq
    logger.proc.send_signal(signal.SIGKILL)
    logger.proc.wait(5)
    assert not is_indexed(path)  # the indexed reader refuses the cut-short file
    out = recover(path)
    assert not out.complete and out.messages > 0
    assert is_indexed(out.out)
    with open(out.out, "rb") as f:
        reader = make_reader(f)
        seqs = [json.loads(msg.data)["seq"] for _, _, msg in
                reader.iter_messages(topics=[f"/{logger.keys.root}/camera/front/color/meta"])]
        md = {r.name: r.metadata for r in reader.iter_metadata()}
    # Every frame up to the last complete chunk, none missing; at most ~1 s (flush_s) lost.
    assert seqs == list(range(1, len(seqs) + 1))
    print("recovered", len(seqs), "of", published, "frames")
    assert len(seqs) >= published - 45, (len(seqs), published)
    assert md["episode"]["episode_id"] == run.episode_id and "recovery" in md
    # The review reads the original too, up to the same point, and says it was cut short.
    frames = sum(1 for msg in messages(path) if msg.topic.endswith("/front/color"))
    assert frames == len(seqs)
