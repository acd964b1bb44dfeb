"""The recorder in-process: real MCAP files read back with the mcap reader; no bus."""

from __future__ import annotations

import json
import os
import time

import numpy as np
from mcap.reader import make_reader

from agent.bus import messages as m
from agent.bus.keys import Keys
from agent.logger.armstate import arm_state_record
from agent.logger.queue import DropQueue
from agent.logger.recorder import Recorder
from agent.logger.settings import LoggerSettings
from agent.logger.synthetic import SyntheticRun
from agent.review.summary import summarize

KEYS = Keys("panda1")


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def make(tmp_path, clock=None, **settings):
    q = DropQueue(settings.pop("queue_frames", 90))
    s = LoggerSettings(dir=str(tmp_path / "runs"), **settings)
    rec = Recorder(s, KEYS.root, {"robot": "panda1", "mode": "sim", "config_json": "{}",
                                  "git_revision": "abc"},
                   drops=q.drops_snapshot, depth=q.depth, clock=clock or time.monotonic)
    return q, rec


def feed(q, rec, key, payload):
    q.push(key, payload if isinstance(payload, bytes) else payload.encode(),
           key.endswith(("/color", "/depth")))
    while (item := q.pop(0)) is not None:
        rec.handle(item)


def counts(path):
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return {c.topic: s.statistics.channel_message_counts.get(c.id, 0) for c in s.channels.values()}


def metadata(path):
    with open(path, "rb") as f:
        return {md.name: md.metadata for md in make_reader(f).iter_metadata()}


def test_episode_is_one_file_with_metadata_and_outcome(tmp_path):
    clock = Clock()
    q, rec = make(tmp_path, clock)
    run = SyntheticRun(KEYS, width=64, height=48)
    feed(q, rec, *run.camera_info())  # before the episode: latched into the file
    feed(q, rec, *run.frame())  # outside: not written, counted
    path = tmp_path / "runs" / "sub" / "ep.mcap"
    feed(q, rec, *run.episode("start", mcap=str(path)))
    for i in range(10):
        feed(q, rec, *run.frame())
        a, t = run.action_and_trace()
        feed(q, rec, *a)
        feed(q, rec, *t)
        feed(q, rec, *run.command())
        feed(q, rec, *run.status())
    feed(q, rec, KEYS.trace, b"\x93garbage")
    feed(q, rec, *run.episode("end", success=True))
    feed(q, rec, *run.command())  # late, within the drain
    clock.t += 0.31
    rec.tick()
    assert rec.files_closed == [str(path)]
    c = counts(path)
    root = "/ecot/panda1"
    assert c[f"{root}/camera/front/color"] == 10
    assert c[f"{root}/camera/front/info"] == 1
    assert c[f"{root}/policy/action"] == c[f"{root}/policy/trace"] == 10
    assert c[f"{root}/executor/command"] == 11
    assert c[f"{root}/supervisor/episode"] == 2
    assert c[f"{root}/latency"] == 10
    md = metadata(path)
    assert md["outcome"]["success"] == "True"
    assert md["git"]["revision"] == "abc"
    assert md["episode"]["model_hash"] == "sha256:synthetic"
    assert md["episode"]["instruction"] == "put the red cube in the bowl"
    assert json.loads(md["logger"]["malformed"]) == {"ecot/panda1/policy/trace": 1}
    assert rec.total.outside_episode == 2  # the early frame and its camera info


def test_times_are_receive_and_source(tmp_path):
    clock = Clock()
    q, rec = make(tmp_path, clock)
    run = SyntheticRun(KEYS, width=64, height=48)
    feed(q, rec, *run.episode("start"))
    _, frame = run.frame()
    feed(q, rec, KEYS.camera("color"), frame)
    feed(q, rec, *run.episode("end"))
    clock.t += 1
    rec.tick()
    with open(rec.files_closed[0], "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/ecot/panda1/camera/front/color"]):
            assert msg.publish_time == frame.t_capture_wall_ns
            assert msg.log_time >= frame.t_capture_wall_ns


def test_frames_are_dropped_first_and_counted():
    q = DropQueue(max_frames=5)
    for i in range(20):
        q.push(KEYS.camera("color"), b"f%d" % i, True)
        q.push(KEYS.command, b"c%d" % i, False)
    got = []
    while (item := q.pop(0)) is not None:
        got.append(item.payload)
    assert [p for p in got if p.startswith(b"c")] == [b"c%d" % i for i in range(20)]
    assert [p for p in got if p.startswith(b"f")] == [b"f%d" % i for i in range(15, 20)]
    assert q.drops == {KEYS.camera("color"): 15}


def test_rotation_splits_parts_that_review_joins(tmp_path):
    clock = Clock()
    q, rec = make(tmp_path, clock, rotate_bytes=150_000, chunk_bytes=32_000)
    run = SyntheticRun(KEYS)
    feed(q, rec, *run.episode("start"))
    for _ in range(12):  # ~40 kB frames
        feed(q, rec, *run.frame())
        rec.tick()
    feed(q, rec, *run.episode("end", success=True))
    clock.t += 1
    rec.tick()
    parts = rec.files_closed
    assert len(parts) >= 3 and parts[1].endswith(".part002.mcap")
    assert sum(counts(p).get("/ecot/panda1/camera/front/color", 0) for p in parts) == 12
    assert metadata(parts[0])["outcome"]["event"] == "rotated"
    summary = summarize(tmp_path / "runs")
    assert len(summary["episodes"]) == 1 and summary["episodes"][0]["outcome"] == "success"
    assert summary["topics"]["/ecot/panda1/camera/front/color"] == 12


def test_disk_budget_deletes_oldest_first_and_says_so(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    for i in range(3):
        p = runs / f"old{i}.mcap"
        p.write_bytes(b"x" * 100_000)
        os.utime(p, (1000 + i, 1000 + i))
    clock = Clock()
    q, rec = make(tmp_path, clock, disk_budget_bytes=250_000)
    run = SyntheticRun(KEYS, width=64, height=48)
    feed(q, rec, *run.episode("start"))
    feed(q, rec, *run.episode("end"))
    clock.t += 1
    rec.tick()
    assert not (runs / "old0.mcap").exists() and (runs / "old2.mcap").exists()
    md = metadata(rec.files_closed[0])
    assert json.loads(md["disk_budget"]["deleted"]) == [str(runs / "old0.mcap")]


def test_stop_mid_episode_and_new_start_close_files_with_reasons(tmp_path):
    q, rec = make(tmp_path)
    run = SyntheticRun(KEYS, width=64, height=48)
    feed(q, rec, *run.episode("start"))
    run.episode_id = "ep-001"
    feed(q, rec, *run.episode("start"))  # no end for ep-000
    rec.close()
    first, second = rec.files_closed
    assert "superseded" in metadata(first)["outcome"]["reason"]
    assert metadata(second)["outcome"]["event"] == "interrupted"


def test_restarted_logger_resumes_an_episode_it_did_not_see_start(tmp_path):
    q, rec = make(tmp_path)
    run = SyntheticRun(KEYS, episode_id="ep-007", width=64, height=48)
    a, t = run.action_and_trace()
    feed(q, rec, *a)
    feed(q, rec, *t)
    rec.close()
    assert rec.files_closed[0].endswith("ep-007-resumed.mcap")
    assert counts(rec.files_closed[0])["/ecot/panda1/policy/action"] == 1


def test_raw_arm_state_is_decoded():
    from franka_node._wire import STATE
    raw = np.zeros(1, STATE)
    raw["version"] = 1
    raw["q"] = np.arange(7) * 0.1
    raw["o_t_ee"] = np.eye(4).reshape(-1, order="F")
    rec = arm_state_record("franka/panda/state", raw.tobytes(), 123)
    body = json.loads(rec.data)
    assert rec.topic == "/franka/panda/state" and body["q_rad"][3] == 0.30000000000000004
    assert body["quaternion_xyzw"] == [0.0, 0.0, 0.0, 1.0]


def test_rgb8_and_depth_frames_use_foxglove_schemas(tmp_path):
    clock = Clock()
    q, rec = make(tmp_path, clock)
    run = SyntheticRun(KEYS, width=32, height=24)
    feed(q, rec, *run.episode("start"))
    mono, wall = m.now_ns()
    rgb = m.Frame(seq=1, camera="front", t_capture_mono_ns=mono, t_capture_wall_ns=wall,
                  width=32, height=24, encoding="rgb8", data=bytes(32 * 24 * 3))
    depth = m.Frame(seq=1, camera="front", t_capture_mono_ns=mono, t_capture_wall_ns=wall,
                    width=32, height=24, encoding="z16", data=bytes(32 * 24 * 2),
                    depth_scale_m=0.001)
    feed(q, rec, KEYS.camera("color"), rgb)
    feed(q, rec, KEYS.camera("depth"), depth)
    feed(q, rec, *run.episode("end"))
    clock.t += 1
    rec.tick()
    with open(rec.files_closed[0], "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schemas["/ecot/panda1/camera/front/color"] == "foxglove.CompressedImage"
    assert schemas["/ecot/panda1/camera/front/depth"] == "foxglove.RawImage"
    assert schemas["/ecot/panda1/supervisor/episode"] == "ecot.EpisodeEvent"


def test_a_slow_disk_never_blocks_the_publisher_and_costs_only_frames():
    from agent.logger.service import WriterThread

    class SlowRecorder:  # a disk that takes 20 ms per message
        def __init__(self):
            self.handled = []

        def handle(self, item):
            time.sleep(0.02)
            self.handled.append(item.key)

        def tick(self):
            pass

        def close(self):
            pass

    q, slow = DropQueue(max_frames=10), SlowRecorder()
    writer = WriterThread(q, slow)
    writer.start()
    t0 = time.monotonic()
    for i in range(200):
        q.push(KEYS.camera("color"), b"x" * 50_000, True)
        if i % 4 == 0:
            q.push(KEYS.command, b"c", False)
            q.push(KEYS.safety_event, b"s", False)
    push_s = time.monotonic() - t0
    writer.stop(timeout_s=30)
    assert push_s < 0.5  # 300 pushes against a 20 ms/message disk
    assert slow.handled.count(KEYS.command) == 50 and slow.handled.count(KEYS.safety_event) == 50
    assert q.drops[KEYS.camera("color")] >= 150 and set(q.drops) == {KEYS.camera("color")}


def test_live_view_serves_on_loopback_and_takes_records(tmp_path):
    import socket

    from agent.logger.sink import LiveView
    live = LiveView("127.0.0.1", 0, "test")
    try:
        assert live.port > 0
        with socket.create_connection(("127.0.0.1", live.port), timeout=2):
            pass
        q = DropQueue()
        rec = Recorder(LoggerSettings(dir=str(tmp_path)), KEYS.root, {}, live=live)
        run = SyntheticRun(KEYS, width=32, height=24)
        for key, msg in (run.frame(), run.status()):
            q.push(key, msg.encode(), False)
            rec.handle(q.pop(0))
        assert set(live._channels) >= {"/ecot/panda1/camera/front/color",
                                       "/ecot/panda1/executor/status"}
    finally:
        live.close()
