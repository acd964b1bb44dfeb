"""`ecot-agent bench faults [--json] [--only NAME,...]`: every fault of `catalog.FAULTS` (and the
bad configs) against the twin through the full agent, one fresh agent per fault.

Per fault: detected within (ms after the onset), arm holding within (ms), the maximum TCP
speed during the fault (from the twin's state), and the outcome (recovered, stopped, unsafe).
Definitions: docs/faults.md and `measure.py`.
"""

from __future__ import annotations

import json
import re
import random
import sys
import tempfile
import time
import traceback
from pathlib import Path

from ..bus.keys import Keys
from .catalog import FAULTS, FaultContext
from .config_faults import BAD_CONFIGS, check_bad_config
from .logs import read_topic
from .measure import MOVING_MPS, FaultResult, healthy_at_end, judge
from .rig import AgentRun, RigError, make_config

# A long episode: the arm keeps working through each fault (the expert takes ~10-20 s). No
# step limit: a flood of injected actions would count as the policy's steps.
EPISODE = {"count": 1, "max_duration_s": 120.0, "max_steps": 0}
RECOVER_S = 12.0


def all_names() -> list[str]:
    return list(FAULTS) + [f"bad_config_{n}" for n in BAD_CONFIGS]


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--only", default="", help="comma-separated fault names: "
                        + ", ".join(all_names()))
    parser.add_argument("--keep", default="", help="keep the runs under this directory")
    parser.add_argument("--seed", type=int, default=0)


def run_fault(name: str, work_dir: Path, seed: int = 0) -> FaultResult:
    """One fault against a fresh agent."""
    if name.startswith("bad_config_"):
        key = name.removeprefix("bad_config_")
        return check_bad_config(work_dir, key, BAD_CONFIGS[key])
    fault = FAULTS[name]
    run, starts = None, 0
    while run is None:
        cfg_path = make_config(work_dir / f"{name}-{starts}" if starts else work_dir / name,
                               episodes=EPISODE)
        starts += 1
        try:
            run = AgentRun.start(cfg_path)
            run.wait_moving()
        except RigError as e:
            if run is not None:
                run.stop()
            run = None
            if starts >= 3:
                raise
            print(f"{name}: the agent did not start ({e}); again", file=sys.stderr)
    try:
        time.sleep(0.5)
        run.wait_moving()
        conf = run.cfg
        ctx = FaultContext(run, work_dir / name, Keys(conf["robot"], conf["camera"]["name"]),
                           random.Random(seed))
        inj, det = fault(ctx)
        wait_recovery(run, inj)
        result = judge(run, name, inj, det, _box(run))
        result.extra["executor_gap_ms"] = _status_gap(run, inj)
        result.extra["restarts"] = {w: p.get("restarts", 0) for w, p in run.pids().items()}
        result.extra["agent_starts"] = starts
        lines = [ln for t, ln in run.lines_since(inj.onset_ns) if det.line and re.search(det.line, ln)]
    finally:
        run.stop()
    result.logged = bool(lines) or _logged(run, result, inj.onset_ns)
    return result


def wait_recovery(run, inj, timeout_s: float = RECOVER_S) -> None:
    """Until every worker is healthy again and the arm has moved since the fault ended (when it
    had to stop), or `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and run.proc.poll() is None:
        moving = [v for t, v, _ in run.observer.speeds(inj.end_ns) if v >= MOVING_MPS]
        if not healthy_at_end(run) and (len(moving) >= 2 or not inj.must_hold):
            time.sleep(1.0)  # a margin to see it stay within limits
            return
        time.sleep(0.1)


def _box(run):
    lim = run.observer.cfg.safety if run.observer else None
    return (lim.workspace_min_m, lim.workspace_max_m)


def _status_gap(run, inj) -> float:
    """The longest silence of the executor's 10 Hz status around the fault, ms."""
    ts = [s.data["t_mono_ns"] for s in run.observer.snapshot("status")
          if inj.onset_ns - 1e9 <= s.data["t_mono_ns"] <= inj.end_ns + 2e9]
    return round(max((b - a for a, b in zip(ts, ts[1:])), default=0) / 1e6, 1)


def _logged(run, result: FaultResult, onset_ns: int) -> bool | None:
    """Whether the run's logs hold the detection: the MCAP's safety events and executor
    statuses, or the supervisor's own line (its stderr is the service's journal)."""
    by = result.detected_by
    if not by:
        return None
    if by.startswith("supervisor:"):
        return True
    events = [e for e in read_topic(run.run_dir, "safety/event") if e["t_mono_ns"] >= onset_ns]
    status = [s for s in read_topic(run.run_dir, "executor/status") if s["t_mono_ns"] >= onset_ns]
    if by.startswith("safety event"):
        kind = by.split()[2].rstrip(":")
        return any(e["kind"] == kind for e in events)
    if by.startswith("executor malformed"):
        return any(s["malformed"] > 0 for s in status)
    if by.startswith("executor "):
        state = by.split()[1].rstrip(":")
        return any(s["state"] == state for s in status)
    # liveliness and node phases are not in the MCAP: any safety event after the onset
    return bool(events)


def format_table(results: list[FaultResult]) -> str:
    head = f"{'fault':<34} {'detected ms':>11} {'holding ms':>10} {'max m/s':>8}  outcome"
    rows = [head, "-" * len(head)]
    for r in results:
        d = "-" if r.detected_ms is None else f"{r.detected_ms:.0f}"
        h = "-" if r.hold_ms is None else f"{r.hold_ms:.0f}"
        rows.append(f"{r.fault:<34} {d:>11} {h:>10} {r.max_ee_speed_mps:>8.3f}  {r.outcome}"
                    + (f"  ({r.detail})" if r.detail and r.outcome != "recovered" else ""))
    return "\n".join(rows)


def run(args) -> int:
    names = [n.strip() for n in args.only.split(",") if n.strip()] or all_names()
    unknown = [n for n in names if n not in all_names()]
    if unknown:
        print(f"ecot-agent: error: unknown faults {unknown}; known: {', '.join(all_names())}",
              file=sys.stderr)
        return 2
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ecot-faults-"))
    results, t0 = [], time.monotonic()
    for name in names:
        try:
            r = run_fault(name, base, args.seed)
        except (RigError, Exception) as e:  # one broken fault run must not hide the others
            r = FaultResult(name, None, None, 0.0, "stopped", detail=f"bench error: {e}")
            traceback.print_exc(file=sys.stderr)
        results.append(r)
        print(f"{name}: {r.outcome} (detected {r.detected_ms}, hold {r.hold_ms}, "
              f"{r.max_ee_speed_mps:.3f} m/s)", file=sys.stderr)
    took = time.monotonic() - t0
    if args.json:
        print(json.dumps({"faults": [r.row() for r in results], "duration_s": round(took, 1)}))
    else:
        print(format_table(results))
        print(f"{len(results)} faults in {took:.0f} s; runs under {base}")
    return 1 if any(r.outcome == "unsafe" for r in results) else 0
