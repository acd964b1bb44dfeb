"""The benchmark's report on a tiny model (a smoke run, not a measurement)."""

import argparse
import json

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner import bench  # noqa: E402
from agent.reasoner.checkpoints import tiny_checkpoint  # noqa: E402


def test_bench_json_report(tmp_path_factory, capsys):
    ckpt = tiny_checkpoint("twin", tmp_path_factory.getbasetemp() / "reasoner-ckpt")
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--model", str(ckpt), "--modes", "fast,fast-exact", "--steps", "1",
                         "--warmup", "1", "--rounds", "1", "--json"])
    assert bench.run(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["modes"]) == {"ecot", "fast", "fast-exact"}
    for r in report["modes"].values():
        assert {"mean", "std", "p50", "p95"} <= set(r["latency_ms"])
        assert {"speedup_vs_ecot", "tokens_generated", "tokens_processed"} <= set(r)
    assert report["modes"]["fast-exact"]["identical_to_ecot"] is True
    assert report["forced_step_lengths"] is True
    b = report["batching"]
    assert b["static"]["decode_slots"] > b["continuous"]["decode_slots"] == b["continuous"]["generated"]


def test_frames_from_a_directory(tmp_path):
    from PIL import Image

    from agent.reasoner.benchframes import load_frames
    for i in range(2):
        Image.new("RGB", (640, 480), (i * 100, 20, 30)).save(tmp_path / f"{i:04d}.png")
    frames = load_frames(str(tmp_path), 5)
    assert len(frames) == 5 and frames[0].shape == (224, 224, 3)
    assert (frames[2] == frames[0]).all()


def test_bench_paces_steps_and_counts_fast_async_refreshes(tmp_path_factory, capsys):
    """--rate-hz: steps start on the worker's schedule; fast-async reports how often its
    background refresh completed."""
    ckpt = tiny_checkpoint("twin", tmp_path_factory.getbasetemp() / "reasoner-ckpt")
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--model", str(ckpt), "--modes", "fast-async", "--steps", "3",
                         "--warmup", "1", "--rounds", "1", "--rate-hz", "2", "--json"])
    assert bench.run(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["rate_hz"] == 2.0
    r = report["modes"]["fast-async"]
    assert 0.0 <= r["refreshes_per_step"] <= 1.0
    assert "refreshes_per_step" not in report["modes"]["ecot"]
