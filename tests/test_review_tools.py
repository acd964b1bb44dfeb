"""`ecot-agent review` on recordings written by the real recorder: the summary's numbers, the
JSON keys, the plot, the video, compare, and recover on a file cut short by hand."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import cv2
import foxglove.messages as fg
import pytest

from agent.bus.keys import Keys
from agent.logger.queue import DropQueue
from agent.logger.recorder import Recorder
from agent.logger.settings import LoggerSettings
from agent.logger.synthetic import SyntheticRun
from agent.review import cli
from agent.review.protowire import compressed_image
from agent.review.reader import is_indexed

KEYS = Keys("panda1")
ROOT = Path(__file__).resolve().parents[1]


def record(tmp_path: Path, name: str = "ep", infer_ms: float = 40.0, steps: int = 40,
           twin_states: tuple = (), move=None) -> Path:
    """A synthetic run's recording; `move(k)`: the MOVE text of the k-th trace (1-based)."""
    q = DropQueue()
    settings = LoggerSettings(dir=str(tmp_path), drain_s=0.0, chunk_bytes=64_000)
    rec = Recorder(settings, KEYS.root, {"robot": "panda1"}, drops=q.drops_snapshot,
                   depth=q.depth)
    run = SyntheticRun(KEYS, episode_id=name, infer_ms=infer_ms, width=320, height=240)

    def send(key, msg):
        q.push(key, msg.encode(), key.endswith("/color"))
        while (item := q.pop(0)) is not None:
            rec.handle(item)

    send(*run.camera_info())
    send(*run.episode("start", mcap=str(tmp_path / f"{name}.mcap")))
    for i in range(steps):
        send(*run.frame())
        if i % 2 == 0:
            a, t = run.action_and_trace()
            if move is not None:
                k = t[1].action_seq
                t = (t[0], replace(t[1], text=" ".join(
                    f"{st['tag']} {move(k) if st['tag'] == 'MOVE:' else st['text']}"
                    for st in t[1].steps)))
            send(*a)
            send(*t)
            time.sleep(0.002)
        send(*run.command(clamp=i % 8 == 0))
        send(*run.status())
        if i % 10 == 5:
            send(*run.safety("clamp" if i < 30 else "workspace"))
    for state in twin_states:
        send(KEYS.twin_state, state)
    send(*run.episode("end", success=True))
    rec.tick()
    return Path(rec.files_closed[0])


def review(*argv: str, capsys) -> tuple[int, str]:
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers())
    args = parser.parse_args(["review", *argv])
    code = args.func(args)
    return code, capsys.readouterr().out


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return record(tmp_path_factory.mktemp("rec"))


def test_summary_json_has_counts_latency_reasoning_and_safety(recording, capsys):
    code, out = review(str(recording), "--json", capsys=capsys)
    s = json.loads(out)
    assert code == 0
    assert s["topics"]["/ecot/panda1/camera/front/color"] == 40
    assert s["topics"]["/ecot/panda1/policy/trace"] == 20
    lat = s["latency_ms"]
    assert set(lat) == {"capture_to_start", "reasoning", "ready_to_sent", "capture_to_sent"}
    assert lat["capture_to_start"]["p50"] == pytest.approx(5.0, abs=0.01)
    assert lat["reasoning"]["p95"] == pytest.approx(40.0, abs=0.01)
    assert 0 <= lat["ready_to_sent"]["p99"] < 50
    assert {"p50", "p95", "p99"} <= set(lat["capture_to_sent"])
    assert s["safety_events"] == {"clamp": 3, "workspace": 1}
    assert s["clamps"] == {"max_step": 5}
    r = s["reasoning"]
    assert r["modes"] == {"fast": 20} and r["tokens_per_step"]["p50"] == 108
    assert r["prefix_cache_hit_rate"] == pytest.approx(9 * 280 / sum(300 + 12 * i
                                                                      for i in range(9)), abs=1e-3)
    assert s["episodes"][0]["outcome"] == "success" and s["dropped_total"] == 0


def test_summary_says_how_often_the_action_follows_its_move(tmp_path, capsys):
    """The synthetic actions go down 2 mm (under the 3 mm counted) with the hand open: a MOVE
    "move down" is not followed, "open gripper" is, "stop" is not counted."""
    def move(k):
        return "stop" if k % 5 == 0 else "move down" if k % 2 else "open gripper"

    path = record(tmp_path, move=move)
    code, out = review(str(path), "--json", capsys=capsys)
    assert code == 0
    assert json.loads(out)["reasoning"]["follows_move"] == {"steps": 16, "followed": 8,
                                                            "rate": 0.5}
    code, out = review(str(path), capsys=capsys)
    assert "action follows its MOVE: 8 of the 16 steps whose MOVE names a motion (50 %)" in out


def _twin_state(i: int, ee, cube, bowl, name: str = "ep"):
    from agent.bus.messages import TwinState
    parked = [0.25, -0.5, -0.7, 0, 0, 0, 1]  # an object the task does not use
    return TwinState(t_sim_s=0.02 * i, t_mono_ns=i, episode_id=name, task="twin-object/cube_bowl",
                     ee_pose=(*ee, 1.0, 0.0, 0.0, 0.0), gripper_width_m=0.08,
                     objects={"red_cube": [*cube, 0, 0, 0, 1], "bowl": [*bowl, 0, 0, 0, 1],
                              "blue_cube": parked}, success=False,
                     info={"object": "red_cube", "stages": [["red_cube", "in", "bowl"]]})


def test_twin_episode_scene_summary(tmp_path, capsys):
    """From the twin's privileged state: the hand low while beside the object (before it is
    lifted), another object pushed, the object lifted; the parked ones are not counted."""
    path = [((0.3, 0.0, 0.45), (0.6, 0.0, 0.02), (0.4, 0.2, 0.0)),
            ((0.35, 0.1, 0.03), (0.6, 0.0, 0.02), (0.4, 0.2, 0.0)),    # low, 25 cm short
            ((0.40, 0.2, 0.02), (0.6, 0.0, 0.02), (0.43, 0.24, 0.0)),  # through the bowl
            ((0.6, 0.01, 0.02), (0.6, 0.0, 0.02), (0.43, 0.24, 0.0)),  # at the cube
            ((0.6, 0.01, 0.10), (0.6, 0.01, 0.10), (0.43, 0.24, 0.0)),  # lifted
            ((0.4, 0.2, 0.015), (0.4, 0.2, 0.10), (0.43, 0.24, 0.0))]  # low again, holding it
    states = tuple(_twin_state(i, *row, name="tw") for i, row in enumerate(path))
    rec = record(tmp_path, name="tw", steps=4, twin_states=states)
    code, out = review(str(rec), "--json", capsys=capsys)
    twin = json.loads(out)["episodes"][0]["twin"]
    assert code == 0 and twin == {"object": "red_cube", "lifted": True, "low_far_z_m": 0.02,
                                  "others_pushed_m": 0.05, "success": False}
    code, text = review(str(rec), capsys=capsys)
    assert ("twin: red_cube lifted; lowest TCP while beside it 0.020 m; other objects pushed "
            "up to 0.050 m") in text
    from agent.review.twin import twin_episode
    assert twin_episode([]) is None
    no_target = _twin_state(0, (0.3, 0.0, 0.45), (0.6, 0.0, 0.02), (0.4, 0.2, 0.0)).to_dict()
    no_target["info"] = {"object": "green_bar"}  # not on the table
    assert twin_episode([no_target]) is None
    good = [st.to_dict() for st in states]
    broken = dict(good[2], ee_pose=[0.4], objects={"red_cube": [0.6, 0.0, 0.02]})
    assert twin_episode(good[:2] + [broken] + good[2:]) == twin  # a malformed state is skipped
    assert twin_episode([{"objects": None}] + good) is None  # no start to measure from


def test_text_summary_plot_and_video(recording, tmp_path, capsys):
    png, mp4 = tmp_path / "r.png", tmp_path / "r.mp4"
    code, out = review(str(recording), "--plot", str(png), "--video", str(mp4), capsys=capsys)
    assert code == 0 and "episode ep: success" in out and "reasoning" in out
    assert png.stat().st_size > 20_000
    cap = cv2.VideoCapture(str(mp4))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 40
    ok, frame = cap.read()
    assert ok and frame.shape[1] == 320 + 560


def test_compare_two_recordings(tmp_path, capsys):
    a, b = record(tmp_path, "a", infer_ms=40.0), record(tmp_path, "b", infer_ms=120.0)
    code, out = review("compare", str(a), str(b), "--json", capsys=capsys)
    rows = {r["metric"]: r for r in json.loads(out)["rows"]}
    assert code == 0 and rows["reasoning p50 ms"]["delta"] == "+80.0"


def test_recover_a_file_cut_short(recording, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert not is_indexed(cut)
    code, out = review(str(cut), "--json", capsys=capsys)
    s = json.loads(out)
    assert code == 0 and not s["files"][0]["complete"]
    assert "incomplete" in s["episodes"][0]["outcome"]
    assert 0 < s["topics"]["/ecot/panda1/camera/front/color"] < 40
    code, out = review("recover", str(cut), capsys=capsys)
    fixed = tmp_path / "cut.recovered.mcap"
    assert code == 0 and is_indexed(fixed) and "recovered" in out
    assert review("recover", str(cut), capsys=capsys)[0] == 2  # never overwrites


def test_protowire_reads_foxglove_compressed_image():
    msg = fg.CompressedImage(timestamp=fg.Timestamp(sec=3, nsec=4), frame_id="cam",
                             data=b"\xff\xd8jpeg", format="jpeg")
    assert compressed_image(msg.encode()) == (b"\xff\xd8jpeg", "jpeg")


COUNTER = ROOT / "tools" / "mcap-count"


@pytest.mark.skipif(shutil.which("node") is None or not (COUNTER / "node_modules" / "@mcap" /
                                                        "core").is_dir(),
                    reason="node or tools/mcap-count/node_modules missing (cd tools/mcap-count "
                           "&& npm ci)")
def test_independent_reader_counts_the_same(recording, capsys):
    out = subprocess.run(["node", str(COUNTER / "count.js"), str(recording)], capture_output=True,
                         text=True, timeout=60, check=True)
    theirs = json.loads(out.stdout)
    _, mine = review(str(recording), "--json", capsys=capsys)
    mine = json.loads(mine)
    assert theirs["topics"] == mine["topics"] and theirs["messages"] == mine["messages"]
    assert {"episode", "config", "git", "outcome", "logger"} <= set(theirs["metadata"])


def test_committed_foxglove_layout_is_current_and_reads_recorded_topics(recording, capsys):
    from agent.review.layout import build, topics
    committed = (ROOT / "configs" / "foxglove" / "ecot-panda1.json").read_text()
    assert committed == build("panda1", "front"), "run: python -m agent.review.layout > " \
                                                  "configs/foxglove/ecot-panda1.json"
    _, out = review(str(recording), "--json", capsys=capsys)
    assert topics(committed) <= set(json.loads(out)["topics"])
