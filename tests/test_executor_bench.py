"""`ecot-agent bench executor`: the real agent with an instrumented executor, figures back."""

from __future__ import annotations

import json
import math

import pytest

from agent_harness import run_agent

pytest.importorskip("mujoco")
pytestmark = pytest.mark.timeout(240)


def test_bench_executor_reports_the_loop_and_the_overhead(tmp_path):
    done = run_agent("bench", "executor", "--policy", "expert", "--duration", "8", "--json",
                     "--keep", str(tmp_path), timeout=200)
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads(done.stdout)
    assert set(r["jitter_ms"]) == {"p50", "p99", "max"} and set(r["overhead_ms"]) == {"p50", "p99"}
    # 8 s of episodes at 50 Hz: hundreds of scheduled ticks, each late by a finite amount.
    assert r["scheduled_ticks"] > 200 and r["ticks"] >= r["scheduled_ticks"]
    assert 0 <= r["jitter_ms"]["p50"] <= r["jitter_ms"]["p99"] <= r["jitter_ms"]["max"]
    assert r["actions_applied"] > 5 and all(math.isfinite(v) for v in r["overhead_ms"].values())
    # An applied action was received before the command it produced was sent.
    assert r["spans_ms"]["received_to_sent"]["p50"] >= 0
