"""`ecot-agent bench logger`: the real logger process over real Zenoh on loopback, fed a
control run (640×480 JPEG frames at 30 fps, actions and traces at the policy rate, 50 Hz
commands and statuses); reports the logger's CPU use, drops, losses and write latency.

Also `python -m agent.logger.bench [--json]`.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

CLK_TCK = os.sysconf("SC_CLK_TCK")


def add_arguments(p) -> None:
    p.add_argument("--duration", type=float, default=20.0, help="measured seconds (default 20)")
    p.add_argument("--fps", type=float, default=30.0, help="camera frames per second")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--policy-hz", type=float, default=5.0, help="actions and traces per second")
    p.add_argument("--command-hz", type=float, default=50.0, help="commands and statuses")
    p.add_argument("--compression", choices=("none", "lz4", "zstd"), default="lz4")
    p.add_argument("--max-cpu", type=float, default=20.0,
                   help="fail above this %% of one core (default 20)")
    p.add_argument("--keep", metavar="DIR", help="keep the recording and the logger's log here")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _feed(bus, run, args, duration_s: float) -> dict:
    """Publishes on a fixed schedule for `duration_s`; returns what was published."""
    period = {"frame": 1 / args.fps, "policy": 1 / args.policy_hz, "command": 1 / args.command_hz}
    t0 = time.monotonic()
    due = dict.fromkeys(period, t0)
    sent = {"frames": 0, "actions": 0, "traces": 0, "commands": 0, "statuses": 0}
    late_ms = 0.0
    while True:
        kind = min(due, key=due.get)
        now = time.monotonic()
        if due[kind] - t0 >= duration_s:
            break
        if due[kind] > now:
            time.sleep(due[kind] - now)
        else:
            late_ms = max(late_ms, (now - due[kind]) * 1e3)
        if kind == "frame":
            bus.publish(*run.frame())
            sent["frames"] += 1
        elif kind == "policy":
            (ka, a), (kt, t) = run.action_and_trace()
            bus.publish(ka, a)
            bus.publish(kt, t)
            sent["actions"] += 1
            sent["traces"] += 1
        else:
            bus.publish(*run.command())
            bus.publish(*run.status())
            sent["commands"] += 1
            sent["statuses"] += 1
        due[kind] += period[kind]
    sent["publisher_max_late_ms"] = round(late_ms, 2)
    return sent


def measure(args, work: Path) -> dict:
    from ..bus.keys import Keys
    from ..bus.session import Bus, open_session
    from ..config import load_config
    from ..review.reader import is_indexed
    from ..review.summary import summarize
    from .synthetic import SyntheticRun

    config = work / "bench.yaml"
    config.write_text(yaml.safe_dump({
        "robot": "bench", "bus": {"anchor": f"tcp/127.0.0.1:{_free_port()}"},
        "arm": {"endpoint": f"tcp/127.0.0.1:{_free_port()}"},
        "logger": {"dir": str(work / "runs"), "compression": args.compression}}))
    cfg = load_config(config)
    keys = Keys(cfg.robot)
    path = work / "runs" / "bench.mcap"
    log_file = open(work / "logger.log", "wb")
    with open_session(cfg.bus, listen_anchor=True) as session:
        bus = Bus(session)
        proc = subprocess.Popen([sys.executable, "-m", "agent.logger", "--config", str(config)],
                                stdout=log_file, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 30
            while not list(session.liveliness().get(keys.health("logger"), timeout=0.5)):
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the logger did not start; see {log_file.name}")
            time.sleep(0.3)
            run = SyntheticRun(keys, width=args.width, height=args.height)
            bus.publish(*run.camera_info())
            bus.publish(*run.episode("start", mcap=str(path)))
            time.sleep(0.3)
            warm = _feed(bus, run, args, 2.0)  # warm-up, not measured
            cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
            sent = _feed(bus, run, args, args.duration)
            cpu1, t1 = _cpu_s(proc.pid), time.monotonic()
            rss = _rss_mib(proc.pid)
            bus.publish(*run.episode("end", success=True))
            deadline = time.monotonic() + 30
            while not is_indexed(path) and time.monotonic() < deadline:
                time.sleep(0.1)
            proc.send_signal(signal.SIGTERM)
            proc.wait(15)
        finally:
            if proc.poll() is None:
                proc.kill()
            bus.close()
            log_file.close()
    summary = summarize(path)
    topics = summary["topics"]
    root = f"/{keys.root}"
    total = {k: warm[k] + sent[k] for k in ("frames", "actions", "traces", "commands")}
    recorded = {"frames": topics.get(f"{root}/camera/front/color", 0),
                "actions": topics.get(f"{root}/policy/action", 0),
                "traces": topics.get(f"{root}/policy/trace", 0),
                "commands": topics.get(f"{root}/executor/command", 0)}
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["logger"]
    cpu = 100 * (cpu1 - cpu0) / (t1 - t0)
    size = path.stat().st_size
    return {
        "logger_cpu_percent_of_one_core": round(cpu, 1),
        "logger_rss_mib": round(rss, 1),
        "measured_s": round(t1 - t0, 2),
        "rates": {"fps": args.fps, "policy_hz": args.policy_hz, "command_hz": args.command_hz,
                  "frame": f"{args.width}x{args.height} jpeg",
                  "jpeg_kib": round(sum(len(j) for j in run.jpegs) / len(run.jpegs) / 1024, 1)},
        "published": total, "recorded": recorded,
        "lost": sum(total.values()) - sum(recorded.values()),
        "dropped": summary["dropped_total"],
        "write_ms": {k.removeprefix("write_ms_"): float(v) for k, v in meta.items()
                     if k.startswith("write_ms_")},
        "file_mib": round(size / (1 << 20), 1),
        "write_mib_per_s": round(size / (1 << 20) / (args.duration + 2.0), 2),
        "compression": args.compression,
        "publisher_max_late_ms": sent["publisher_max_late_ms"],
        "recording": str(path),
    }


def run(args) -> int:
    if args.keep:
        work = Path(args.keep)
        work.mkdir(parents=True, exist_ok=True)
        result = measure(args, work)
    else:
        with tempfile.TemporaryDirectory(prefix="ecot-bench-logger-") as tmp:
            result = measure(args, Path(tmp))
            result["recording"] = "(deleted; pass --keep DIR)"
    ok = result["dropped"] == 0 and result["lost"] == 0 and \
        result["logger_cpu_percent_of_one_core"] <= args.max_cpu
    result["ok"] = ok
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        w = result["write_ms"]
        print(f"logger: {result['logger_cpu_percent_of_one_core']:.1f} % of one core "
              f"(target <= {args.max_cpu:.0f} %), RSS {result['logger_rss_mib']:.0f} MiB, "
              f"over {result['measured_s']:.1f} s")
        print(f"  fed {result['rates']['frame']} ({result['rates']['jpeg_kib']} KiB) at "
              f"{args.fps:g} fps, actions+traces at {args.policy_hz:g} Hz, commands+statuses at "
              f"{args.command_hz:g} Hz")
        print(f"  published {result['published']}")
        print(f"  recorded  {result['recorded']}")
        print(f"  dropped {result['dropped']}, lost {result['lost']}; write latency p50 "
              f"{w.get('p50', float('nan')):.2f} ms, p99 {w.get('p99', float('nan')):.2f} ms, "
              f"max {w.get('max', float('nan')):.2f} ms; {result['file_mib']} MiB "
              f"({result['write_mib_per_s']} MiB/s, {args.compression})")
        print("  " + ("OK" if ok else "FAILED the target"))
    return 0 if ok else 1


if __name__ == "__main__":
    import argparse
    parser = argparse.ArgumentParser(prog="python -m agent.logger.bench", description=__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
