"""Benchmark every mode in one process, on one engine, on the same frames.

    python -m agent.reasoner.bench --model tiny --engine transformers --modes ecot,fast --steps 12
    python -m agent.reasoner.bench ... --json

Per mode: latency per control step (mean +- std, p50, p95), tokens generated and processed per
step, speedup vs `ecot` measured in the same run; `fast-exact` also reports whether its traces
and actions are identical to `ecot`'s. The first `--warmup` steps of each mode (the bootstrap
trace of the fast modes) are run but not timed. With random weights each step's length is forced
to ECoT's real step lengths (budget.py) so that latency reflects real traces.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import time

import numpy as np

from .benchframes import load_frames
from .budget import Budget

ALL_MODES = "ecot,ecot-5step,ecot-async,ecot-quant,fast,fast-async,fast-exact"
INSTRUCTION = "put the red block in the blue bowl"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="tiny", help="checkpoint dir, `twin` or `tiny`")
    p.add_argument("--engine", default="transformers",
                   choices=["transformers", "transformers-cb", "vllm"],
                   help="transformers-cb: transformers' own continuous batching (the contrast)")
    p.add_argument("--modes", default=ALL_MODES, help=f"comma list (default {ALL_MODES})")
    p.add_argument("--steps", type=int, default=12, help="timed control steps per mode")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps first (bootstrap)")
    p.add_argument("--rounds", type=int, default=2,
                   help="run all modes this many times, alternating, and pool the timings "
                        "(spreads a busy machine's noise over every mode)")
    p.add_argument("--frames", default="synthetic",
                   help="synthetic | static | a directory of .png/.jpg frames")
    p.add_argument("--budget", default="auto", choices=["auto", "on", "off"],
                   help="force ECoT step lengths: auto = only for random weights")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--duration-s", type=float, default=0.0,
                   help="soak: run the last mode this long and report RSS growth")
    p.add_argument("--rate-hz", type=float, default=0.0,
                   help="start steps at most this often, as the worker's policy.rate_hz paces "
                        "them (0: back to back)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_observation(policy, frame, t: int):
    """One benchmark step's input; a policy that takes the arm's state gets its training
    data's mean state (the benchmark's frames carry none)."""
    from .schedulers import Observation
    return Observation(frame, INSTRUCTION, t, policy.proprio_mean or None)


def run_mode(sched, frames, warmup: int, rate_hz: float = 0.0) -> list:
    """One episode over `frames`: the decisions (the first `warmup` are not timed). `rate_hz`
    > 0: a step starts at most that often, on a fixed schedule, as the reasoning worker paces
    them (a step longer than the period starts the next one at once); 0: back to back."""
    decisions = []
    sched.reset()
    period_ns, next_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0, time.monotonic_ns()
    for t, f in enumerate(frames):
        if period_ns:
            time.sleep(max(0, next_ns - time.monotonic_ns()) / 1e9)
            next_ns = max(next_ns + period_ns, time.monotonic_ns())
        cpu0 = time.process_time_ns()
        d = sched.step(bench_observation(sched.policy, f, t))
        d.extra["cpu_ms"] = (time.process_time_ns() - cpu0) / 1e6
        if hasattr(sched, "refreshes"):  # fast-async: background refreshes completed so far
            d.extra["refreshes_done"] = sched.refreshes
        decisions.append(d)
    if hasattr(sched, "drain"):
        sched.drain()
    return decisions


def summarize(episodes: list[list], warmup: int) -> dict:
    timed = [d for ep in episodes for d in ep[warmup:]]
    lat = [d.latency_ms for d in timed]
    cpu = [d.extra["cpu_ms"] for d in timed]
    return {"cpu_ms": {"mean": float(np.mean(cpu)), "std": float(np.std(cpu))},
            "latency_ms": {"mean": float(np.mean(lat)), "std": float(np.std(lat)),
                           "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95))},
            "tokens_generated": float(np.mean([d.tokens_generated for d in timed])),
            "tokens_processed": float(np.mean([d.tokens_processed for d in timed])),
            "cache_hit_tokens": float(np.mean([d.cache_hit_tokens for d in timed])),
            **_refresh_rate(episodes, warmup),
            "_decisions": episodes[0]}


def _refresh_rate(episodes: list[list], warmup: int) -> dict:
    """fast-async: background reasoning refreshes completed per timed step (1/k: the trace
    the action reads is renewed every k steps; 0 would be a starved refresh)."""
    done = [ep[-1].extra["refreshes_done"] - ep[warmup - 1].extra["refreshes_done"]
            for ep in episodes if warmup >= 1 and "refreshes_done" in ep[-1].extra]
    steps = sum(len(ep) - warmup for ep in episodes)
    return {"refreshes_per_step": sum(done) / steps} if done else {}


def batching_contrast(policy, engine, frames, budget) -> dict:
    """One fast step's N+1 requests on static (left-padded) vs continuous batching."""
    from .engines import make_engine
    from .schedulers import make_scheduler
    from .schedulers.base import Ctx
    from .schedulers.fast import fan_out
    sched = make_scheduler("fast", engine, budget)
    sched.step(bench_observation(policy, frames[0], 0))
    out = {}
    static = make_engine("transformers-static", policy)
    try:
        for name, eng in (("continuous", engine), ("static", static)):
            sched.engine = eng
            ctx = Ctx(sched, bench_observation(policy, frames[1], 1))
            n0 = eng.tokens_processed()
            res = [f.result() for f in fan_out(ctx, sched._prev, list(sched.order) + ["ACTION:"])]
            lens = [len(r.ids) for r in res]
            out[name] = {"tokens_processed": eng.tokens_processed() - n0,
                         "decode_slots": (len(lens) * max(lens)) if name == "static" else sum(lens),
                         "generated": sum(lens)}
    finally:
        static.close()
    gen = out["continuous"]["generated"]
    out["padding_waste_static"] = 1 - gen / out["static"]["decode_slots"]
    return out


def run(args) -> int:
    if not args.json:
        print(table(measure(args)))
        return 0
    # --json prints one JSON object on stdout: vLLM logs to stdout (its handler and its engine
    # process), so everything else goes to stderr meanwhile, at the Python and the fd level.
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            report = measure(args)
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
    print(json.dumps(report, indent=2))
    return 0


def measure(args) -> dict:
    """Every requested mode on the same frames, in one process: the report."""
    from .runtime import ReasonerSpec, build_reasoner
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if "ecot" not in modes:
        modes = ["ecot"] + modes
    force = {"auto": None, "on": True, "off": False}[args.budget]
    spec = ReasonerSpec(model=args.model, engine=args.engine, mode="ecot", device=args.device,
                        force_budget=force)
    base = build_reasoner(spec)
    policy, engine = base.policy, base.engine
    forced = base.scheduler.budget is not None
    budget = Budget() if forced else None
    frames = load_frames(args.frames, args.warmup + args.steps)
    report = {"model": str(policy.ckpt_dir), "engine": args.engine,
              "load_average_start": list(os.getloadavg()), "frames": args.frames,
              "steps": args.steps, "rate_hz": args.rate_hz, "forced_step_lengths": forced,
              "modes": {}}
    from .schedulers import SCHEDULERS, make_scheduler
    episodes, quant = {m: [] for m in modes}, {}
    rss0 = rss_mb()
    for rnd in range(args.rounds):
        for mode in modes:
            if SCHEDULERS[mode].quantize:  # its own (quantised) model, on the transformers engine
                if mode not in quant:
                    quant[mode] = build_reasoner(ReasonerSpec(
                        model=str(policy.ckpt_dir), engine="transformers", mode=mode,
                        device=args.device, force_budget=forced))
                sched = quant[mode].scheduler
            else:
                sched = make_scheduler(mode, engine, budget)
            episodes[mode].append(run_mode(sched, frames, args.warmup, args.rate_hz))
            if not SCHEDULERS[mode].quantize:
                sched.close()
            ms = np.mean([d.latency_ms for d in episodes[mode][-1][args.warmup:]])
            print(f"# round {rnd + 1}: {mode}: {ms:.0f} ms", file=sys.stderr)
    for r in quant.values():
        r.close()
    for mode in modes:
        report["modes"][mode] = summarize(episodes[mode], args.warmup)
    report["rss_growth_mb"] = rss_mb() - rss0
    ref = report["modes"]["ecot"]
    for mode, res in report["modes"].items():
        res["speedup_vs_ecot"] = ref["latency_ms"]["mean"] / res["latency_ms"]["mean"]
        res["cpu_speedup_vs_ecot"] = ref["cpu_ms"]["mean"] / res["cpu_ms"]["mean"]
    if "fast-exact" in report["modes"]:
        report["modes"]["fast-exact"]["identical_to_ecot"] = identical(
            ref["_decisions"], report["modes"]["fast-exact"]["_decisions"])
    if args.engine.startswith("transformers"):
        report["batching"] = batching_contrast(policy, engine, frames, budget)
    if args.duration_s > 0:
        report["soak"] = soak(make_scheduler(modes[-1], engine, budget), frames, args.duration_s)
    for res in report["modes"].values():
        res.pop("_decisions")
    base.close()
    report["load_average_end"] = list(os.getloadavg())
    return report


def identical(ref, got) -> bool:
    return all(a.steps == b.steps and a.action_ids == b.action_ids for a, b in zip(ref, got))


def soak(sched, frames, duration_s: float) -> dict:
    """Runs one mode for `duration_s`; RSS sampled each minute (no growth = flat)."""
    t_end, t, samples, next_sample = time.monotonic() + duration_s, 0, [], 0.0
    while time.monotonic() < t_end:
        sched.step(bench_observation(sched.policy, frames[t % len(frames)], t))
        t += 1
        if time.monotonic() >= next_sample:
            samples.append(round(rss_mb(), 1))
            next_sample = time.monotonic() + 60
    sched.close()
    return {"mode": sched.name, "steps": t, "rss_mb": samples,
            "growth_mb_after_first_minute": samples[-1] - samples[min(1, len(samples) - 1)]}


def table(report: dict) -> str:
    rows = [f"model {report['model']}  engine {report['engine']}  frames {report['frames']}  "
            f"steps {report['steps']}  rate {report['rate_hz'] or 'back to back'}  "
            f"forced step lengths {report['forced_step_lengths']}  "
            f"load average {report['load_average_start'][0]:.1f} -> {report['load_average_end'][0]:.1f}",
            f"{'mode':<11} {'mean ± std ms':>16} {'p50':>7} {'p95':>7} {'gen/step':>9} "
            f"{'proc/step':>10} {'hits/step':>10} {'speedup':>8} {'cpu ms':>7} {'cpu x':>6}  notes"]
    for mode, r in report["modes"].items():
        lat = r["latency_ms"]
        note = f"identical_to_ecot={r['identical_to_ecot']}" if "identical_to_ecot" in r else \
            f"refreshes/step={r['refreshes_per_step']:.2f}" if "refreshes_per_step" in r else ""
        rows.append(f"{mode:<11} {lat['mean']:>8.0f} ± {lat['std']:<5.0f} {lat['p50']:>7.0f} "
                    f"{lat['p95']:>7.0f} {r['tokens_generated']:>9.0f} {r['tokens_processed']:>10.0f} "
                    f"{r['cache_hit_tokens']:>10.0f} {r['speedup_vs_ecot']:>7.2f}x "
                    f"{r['cpu_ms']['mean']:>7.0f} {r['cpu_speedup_vs_ecot']:>5.2f}x  {note}")
    if "batching" in report:
        b = report["batching"]
        rows.append(f"one fast step, N+1 requests: decode slots static {b['static']['decode_slots']} "
                    f"vs continuous {b['continuous']['decode_slots']} (padding waste "
                    f"{100 * b['padding_waste_static']:.0f}%); tokens processed static "
                    f"{b['static']['tokens_processed']} vs continuous {b['continuous']['tokens_processed']}")
    if "soak" in report:
        rows.append(f"soak {report['soak']}")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Benchmark the reasoner's modes.")
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
