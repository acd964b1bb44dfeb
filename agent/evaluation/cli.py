"""`python -m agent.evaluation` (and `ecot-agent eval`): the paper's tables for the twin."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from .plan import MAIN_SUITES, OOD_SUITE, TABLE1_MODES, EvalSettings, default_checkpoint

AF_MODES = ("ecot", "fast", "fast-async")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suites", default="all", help=f"comma list or `all` ({','.join(MAIN_SUITES)})")
    p.add_argument("--ood", action="store_true", help=f"also the held-out {OOD_SUITE} suite")
    p.add_argument("--modes", default=",".join(TABLE1_MODES), help="comma list of modes")
    p.add_argument("--episodes", type=int, default=EvalSettings.episodes,
                   help="episodes per suite and mode (spread over the suite's tasks)")
    p.add_argument("--checkpoint", default=default_checkpoint(),
                   help="policy.model: a checkpoint directory, `twin` or `tiny` (default: the "
                        "shipped agent/reasoner/checkpoints/twin-v4)")
    p.add_argument("--engine", default=EvalSettings.engine, choices=("transformers", "vllm"))
    p.add_argument("--max-steps", type=int, default=EvalSettings.max_steps_per_stage,
                   help="policy steps per episode and stage (twin-long: 2 stages)")
    p.add_argument("--max-duration-s", type=float, default=EvalSettings.max_duration_s,
                   help="wall-clock cap per episode (0: 2 s per allowed step)")
    p.add_argument("--action-ttl-s", type=float, default=EvalSettings.action_ttl_s,
                   help="policy.action_ttl_s and safety.max_action_ttl_s for every mode")
    p.add_argument("--stop-after-s", type=float, default=EvalSettings.stop_after_s,
                   help="safety.stop_after_s (must stay under franka-node's 2 s)")
    p.add_argument("--settle-s", type=float, default=EvalSettings.settle_s,
                   help="policy.settle_s for every mode: each step's frame is captured this long "
                        "after the previous action (default: the base config's)")
    p.add_argument("--stage-confirm-steps", type=int, default=EvalSettings.stage_confirm_steps,
                   help="policy.stage_confirm_steps for every mode: frames in a row the stage "
                        "head must pick a new plan step on before SUBTASK moves to it "
                        "(default: the base config's)")
    p.add_argument("--layout-memory-frames", type=int, default=EvalSettings.layout_memory_frames,
                   metavar="N",
                   help="policy.layout_memory_frames for every mode: an object the layout heads "
                        "lose while another of its name is seen stays listed (0: off; default: "
                        "the base config's)")
    p.add_argument("--hand-hold-steps", type=int, default=EvalSettings.hand_hold_steps,
                   metavar="N",
                   help="policy.hand_hold_steps for every mode: a changed hand is kept for N "
                        "steps (0 or 1: off; default: the base config's)")
    p.add_argument("--heads-shift-px", type=int, default=EvalSettings.heads_shift_px,
                   metavar="PX",
                   help="policy.heads_shift_px for every mode: the layout heads also read 4 "
                        "copies of the frame moved PX pixels diagonally, their places averaged "
                        "(0: off; default: the base config's)")
    p.add_argument("--hand", choices=("policy", "move"), default=EvalSettings.hand,
                   help="policy.hand for every mode: `move` sets the action's hand as the "
                        "trace's MOVE names it (default: the base config's)")
    p.add_argument("--seed", type=int, default=EvalSettings.seed)
    p.add_argument("--parallel", type=int, default=max(1, (os.cpu_count() or 2) // 4),
                   help="jobs at once (each is 4 worker processes)")
    p.add_argument("--ablation", action="store_true", help="also Table 4 (update frequency)")
    p.add_argument("--ablation-suite", default="twin-object")
    p.add_argument("--af", action=argparse.BooleanOptionalAction, default=True,
                   help="action faithfulness on recorded frames")
    p.add_argument("--af-modes", default=",".join(AF_MODES))
    p.add_argument("--af-data", default="/work/data/twin-demos", help="demonstrations directory")
    p.add_argument("--af-episodes", type=int, default=4)
    p.add_argument("--af-window", type=int, default=6, help="consecutive steps per episode")
    p.add_argument("--no-logger", action="store_true", help="no MCAP recording")
    p.add_argument("--report", help="write REPORT.md, plots and summary.json here")
    p.add_argument("--work-dir", help="job configs, logs and MCAP files (default: REPORT/jobs)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--dry-run", action="store_true", help="print the plan and the estimate only")


def _list(value: str, every: tuple[str, ...]) -> list[str]:
    return list(every) if value == "all" else [v.strip() for v in value.split(",") if v.strip()]


def run(args) -> int:
    from agent.reasoner.schedulers import SCHEDULERS
    from .ablation import ABLATION_ROWS
    from .jobs import run_jobs
    from .plan import estimate_s, list_tasks, make_jobs, reuse_results, split_reused
    from .report import machine, python_loop_ms, summarize, write_report
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else \
        (lambda *a: print(*a, flush=True))
    s = EvalSettings(checkpoint=args.checkpoint, engine=args.engine, episodes=args.episodes,
                     max_steps_per_stage=args.max_steps,
                     max_duration_s=args.max_duration_s, seed=args.seed,
                     action_ttl_s=args.action_ttl_s, stop_after_s=args.stop_after_s,
                     settle_s=args.settle_s, stage_confirm_steps=args.stage_confirm_steps,
                     hand=args.hand, layout_memory_frames=args.layout_memory_frames,
                     hand_hold_steps=args.hand_hold_steps,
                     heads_shift_px=args.heads_shift_px, logger=not args.no_logger)
    modes = _list(args.modes, TABLE1_MODES)
    unknown = [m for m in modes if m not in SCHEDULERS]
    if unknown:
        print(f"unknown modes {unknown}; choose from {sorted(SCHEDULERS)}", file=sys.stderr)
        return 2
    registry = list_tasks()
    suites = _list(args.suites, MAIN_SUITES) + ([OOD_SUITE] if args.ood else [])
    jobs = make_jobs(registry, suites, modes, s)
    skipped, reused = {}, []
    if args.ablation:
        runnable = [m for m in ABLATION_ROWS.values() if m in SCHEDULERS]
        skipped = {m: "mode not registered in agent.reasoner.schedulers.SCHEDULERS (see "
                      "agent/evaluation/ablation.py)" for m in ABLATION_ROWS.values()
                   if m not in SCHEDULERS}
        labels = {m: k for k, m in ABLATION_ROWS.items()}
        ablation, reused = split_reused(
            jobs, make_jobs(registry, [args.ablation_suite], runnable, s, "ablation", labels))
        jobs += ablation
    typical, worst = estimate_s(jobs, s, args.parallel)
    say(f"{len(jobs)} jobs ({sum(j.episodes for j in jobs)} episodes, {args.parallel} at once): "
        f"about {typical / 60:.0f} min, at most {worst / 60:.0f} min"
        + (f"; the ablation's {', '.join(sorted({j.mode for j in reused}))} rows are Table 1's "
           "runs" if reused else "")
        + (f"; then action faithfulness on {args.af_episodes} x {args.af_window} frames for "
           f"{args.af_modes}" if args.af else ""))
    if s.action_ttl_s > 0.5 or s.stop_after_s > 1.0:
        say(f"safety for this evaluation: max_action_ttl_s {s.action_ttl_s} s (default 0.5), "
            f"stop_after_s {s.stop_after_s} s (default 1.0), the same for every mode")
    if args.dry_run:
        for j in jobs:
            say(f"  {j.group:<8} {j.mode:<20} {j.task:<42} x{j.episodes}")
        for j in reused:
            say(f"  {j.group:<8} {j.mode:<20} {j.task:<42} (Table 1's run)")
        return 0
    report_dir = Path(args.report) if args.report else None
    work = Path(args.work_dir) if args.work_dir else (
        report_dir / "jobs" if report_dir else Path(tempfile.mkdtemp(prefix="ecot-eval-")))
    host_ms = python_loop_ms()  # before the episodes load the host
    t0 = time.monotonic()
    results = run_jobs(jobs, s, work, args.parallel, log=say)
    results += reuse_results(results, reused)
    summary = {"modes": summarize(results, "table1")}
    if args.ablation:
        summary["ablation"] = summarize(results, "ablation")
        summary["ablation_skipped"] = skipped
    if args.af:
        from .faithfulness import action_faithfulness, frame_windows
        from agent.reasoner.checkpoints import resolve_model
        model = str(resolve_model(s.checkpoint)) if s.checkpoint in ("twin", "tiny") else s.checkpoint
        try:
            windows = frame_windows(args.af_data, args.af_episodes, args.af_window, s.seed)
            summary["faithfulness"] = action_faithfulness(model, _list(args.af_modes, AF_MODES),
                                                          windows, s.engine, log=say)
        except FileNotFoundError as e:
            say(f"action faithfulness skipped: {e}")
    settings = {**asdict(s), "suites": suites, "ood": args.ood, "modes": modes,
                "ablation_suite": args.ablation_suite if args.ablation else None,
                "parallel": args.parallel, "wall_s": round(time.monotonic() - t0, 1),
                "work_dir": str(work), **machine(), "python_loop_ms": host_ms}
    summary["settings"] = settings
    if report_dir:
        path = write_report(report_dir, summary, settings)
        say(f"report: {path}")
    if args.json:
        print(json.dumps(summary))
    else:
        for mode, m in summary["modes"].items():
            lat = m["latency_ms"]
            sr = "n/a" if m["success_rate"] is None else f"{100 * m['success_rate']:.0f} %"
            say(f"{mode:<12} success {sr:>6}  latency {lat['mean']} ± {lat['std']} ms "
                f"({lat['n']} steps)")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent.evaluation", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))
