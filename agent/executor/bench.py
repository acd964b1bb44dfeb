"""`ecot-agent bench executor [--json]`: the executor's 50 Hz loop jitter while the reasoning
worker and the logger run, and the agent's own overhead from camera capture to the command
being sent, model time excluded.

How (instrumented, by wrapping; nothing in the product changes): the bench runs the real
supervisor, twin, logger and policy, and the real executor worker with its `Executor` wrapped
(`TimedExecutor`: `tick(now)` and `offer(action)` record their monotonic stamps, written to
`$ECOT_EXECUTOR_TICKS` at exit). `python -m agent.executor.bench --config FILE` is that
worker; the supervisor starts it in place of `agent.executor`.

    jitter_ms:   how late each scheduled tick starts after its deadline (the loop's release
                 jitter, as cyclictest measures it), over every scheduled tick of the run;
                 the extra ticks a new action triggers between them are not in it
    overhead_ms: (t_sent - t_capture) - (t_ready - t_start) per applied action: the Command's
                 send stamp minus the frame's capture stamp, less the policy's own inference
                 span (Action.t_start..t_ready); components are in `spans_ms`.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .core import Executor

TICKS_ENV = "ECOT_EXECUTOR_TICKS"


class TimedExecutor(Executor):
    """The product's Executor, with each tick's and each action's arrival stamp recorded."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.tick_ns: list[int] = []
        self.offer_ns: dict[str, int] = {}

    def tick(self, now):
        self.tick_ns.append(now)
        return super().tick(now)

    def offer(self, action, now_mono, now_wall):
        self.offer_ns[f"{action.source}/{action.seq}"] = now_mono
        return super().offer(action, now_mono, now_wall)


def _worker_body(ctx) -> None:
    from .__main__ import body

    def save_ticks(ex, proc) -> None:
        out = os.environ.get(TICKS_ENV)
        if out:
            late = proc.lateness_log if proc is not None else []
            Path(out).write_text(json.dumps({"tick_ns": ex.tick_ns, "offer_ns": ex.offer_ns,
                                             "lateness_ns": late or [],
                                             "rate_hz": ctx.cfg.executor.rate_hz}))

    body(ctx, make_executor=TimedExecutor, on_exit=save_ticks)


def worker_main(argv=None) -> int:
    from ..worker import run_worker, worker_argv
    return run_worker("executor", worker_argv(argv), _worker_body)


# -- the bench -------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of episodes")
    parser.add_argument("--policy", choices=("auto", "reasoner", "expert"), default="auto",
                        help="auto: the reasoner (tiny model) if it starts, else the expert")
    parser.add_argument("--keep", default="", help="keep the run under this directory")
    parser.add_argument("--camera-encoding", choices=("jpeg", "rgb8"), default="",
                        help="camera.encoding for the run (default: configs/sim.yaml's)")


def _pct(values, q) -> float:
    return round(float(np.percentile(values, q)), 3) if len(values) else float("nan")


def summarize(ticks: dict, actions: dict, commands: list) -> dict:
    t = np.asarray(ticks["tick_ns"], dtype=np.int64)
    jitter = np.asarray(ticks["lateness_ns"], dtype=np.float64) / 1e6
    over, spans = [], {"capture_to_start": [], "model": [], "ready_to_received": [],
                       "received_to_sent": []}
    seen = set()
    for c in commands:
        key = c.get("_key")
        a = actions.get(key)
        if a is None or key in seen or c["kind"] != "move":
            continue
        seen.add(key)
        recv = ticks["offer_ns"].get(key)
        model = a["t_ready_mono_ns"] - a["t_start_mono_ns"]
        over.append((c["t_sent_mono_ns"] - a["t_capture_mono_ns"] - model) / 1e6)
        spans["capture_to_start"].append((a["t_start_mono_ns"] - a["t_capture_mono_ns"]) / 1e6)
        spans["model"].append(model / 1e6)
        if recv is not None:
            spans["ready_to_received"].append((recv - a["t_ready_mono_ns"]) / 1e6)
            spans["received_to_sent"].append((c["t_sent_mono_ns"] - recv) / 1e6)
    return {"jitter_ms": {"p50": _pct(jitter, 50), "p99": _pct(jitter, 99),
                          "max": round(float(jitter.max()), 3) if len(jitter) else float("nan")},
            "overhead_ms": {"p50": _pct(over, 50), "p99": _pct(over, 99)},
            "spans_ms": {k: {"p50": _pct(v, 50), "p99": _pct(v, 99)} for k, v in spans.items()},
            "ticks": int(len(t)), "scheduled_ticks": int(len(jitter)),
            "actions_applied": len(over)}


def _run_agent(cfg, config_path: Path, run_dir: Path, ticks_path: Path, duration_s: float):
    from ..bus.keys import Keys
    from ..bus.messages import Action, Command
    from ..bus.session import Bus, open_session
    from ..supervisor import write_config
    from ..supervisor.episodes import EpisodeRunner
    from ..supervisor.health import HealthTracker
    from ..supervisor.runner import Supervisor
    from ..workers import WorkerSpec, workers_for
    write_config(cfg, config_path)
    specs = [WorkerSpec(s.name, "agent.executor.bench", s.critical) if s.name == "executor"
             else s for s in workers_for(cfg)]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NOTIFY_", "WATCHDOG_"))}
    env.update({TICKS_ENV: str(ticks_path), "MUJOCO_GL": env.get("MUJOCO_GL", "egl")})
    actions, commands, lock = {}, [], threading.Lock()
    stopping = threading.Event()
    with open_session(cfg.bus, listen_anchor=True) as session:
        bus, keys = Bus(session), Keys(cfg.robot, cfg.camera.name)

        def on_action(m, k):
            with lock:
                actions[f"{m.source}/{m.seq}"] = m.to_dict()

        def on_command(m, k):
            with lock:
                commands.append(dict(m.to_dict(), _key=None))
        bus.subscribe(keys.action, Action, on_action)
        bus.subscribe(keys.command, Command, on_command)
        health = HealthTracker(session, keys)
        sup = Supervisor(cfg, config_path, run_dir, health, stopping, specs=specs, env=env)
        runner = EpisodeRunner(cfg, bus, keys, run_dir, health, stopping)
        try:
            sup.start_all()
            t0, i = time.monotonic(), 0
            while time.monotonic() - t0 < duration_s and not stopping.is_set():
                runner.run(i, run_dir.name)
                i += 1
        finally:
            sup.stop_all(before_stop=lambda: runner.disarm("bench over"))
            health.close()
            bus.close()
    with lock:
        by_seq = {}
        for key, a in actions.items():
            by_seq.setdefault(a["seq"], []).append(key)
        for c in commands:  # a Command names its action by seq; the source is the policy's
            keys_ = by_seq.get(c["action_seq"], [])
            c["_key"] = keys_[0] if len(keys_) == 1 else None
    return actions, commands, sup.failure


def reasoner_works(config_path: Path, timeout_s: float = 240.0) -> str:
    """'' if the reasoning worker starts with this config, else why not."""
    import subprocess
    from ..faults.rig import agent_env
    p = subprocess.Popen([sys.executable, "-m", "agent.reasoner.worker", "--config",
                          str(config_path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, env=agent_env())
    lines, deadline = [], time.monotonic() + timeout_s
    for line in p.stdout:
        lines.append(line.rstrip())
        if "policy: ready" in line or time.monotonic() > deadline:
            break
    ok = any("policy: ready" in ln for ln in lines)
    p.terminate()
    try:
        p.wait(20)
    except subprocess.TimeoutExpired:
        p.kill()
    return "" if ok else (lines[-1] if lines else "no output")


def run(args) -> int:
    from ..config import load_config
    from ..faults.rig import make_config
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ecot-exbench-"))
    kind, why = args.policy, ""
    camera = {"encoding": args.camera_encoding} if args.camera_encoding else {}
    path = make_config(base, policy={"kind": "reasoner", "model": "tiny"},
                       episodes={"count": 1, "max_duration_s": args.duration}, camera=camera)
    if kind == "auto":
        why = reasoner_works(path)
        kind = "reasoner" if not why else "expert"
        if why:
            print(f"the reasoner did not start ({why}); using the expert", file=sys.stderr)
    cfg = load_config(path)
    cfg = replace(cfg, policy=replace(cfg.policy, kind=kind))
    run_dir = base / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = replace(cfg, logger=replace(cfg.logger, dir=str(run_dir)))
    ticks_path = run_dir / "ticks.json"
    actions, commands, failure = _run_agent(cfg, run_dir / "config.yaml", run_dir, ticks_path,
                                            args.duration)
    if not ticks_path.exists():
        print(f"ecot-agent: error: the executor wrote no tick stamps ({failure or 'no reason'})",
              file=sys.stderr)
        return 1
    result = summarize(json.loads(ticks_path.read_text()), actions, commands)
    result.update(policy=kind, cores=os.cpu_count(), run_dir=str(run_dir))
    if args.json:
        print(json.dumps(result))
    else:
        j, o = result["jitter_ms"], result["overhead_ms"]
        print(f"executor loop jitter (ms): p50 {j['p50']}  p99 {j['p99']}  max {j['max']}  "
              f"({result['ticks']} ticks at {cfg.executor.rate_hz:g} Hz)")
        print(f"overhead capture -> command sent, model excluded (ms): p50 {o['p50']}  "
              f"p99 {o['p99']}  ({result['actions_applied']} actions, policy {kind})")
        for name, v in result["spans_ms"].items():
            print(f"  {name:<18} p50 {v['p50']}  p99 {v['p99']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(worker_main())
