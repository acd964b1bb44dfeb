"""The scripted expert's success rate per suite, in process (no bus), faster than real time, over
worker processes. Episode i of a suite runs task i mod n_tasks with seed `seed0 + i`.

    python -m sim_twin.evaluate --suite all --episodes 50 --json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass

from .suites import resolve_suites

PHYSICS_HZ = 1000
MAX_SIM_S_PER_STAGE = 40.0


@dataclass(frozen=True)
class Job:
    suite: str
    task: str
    seed: int
    noise: bool = False
    physics_hz: int = PHYSICS_HZ
    turn: bool = True  # ExpertParams.turn


def suite_jobs(suite, episodes: int, seed0: int = 0, noise: bool = False,
               physics_hz: int = PHYSICS_HZ, turn: bool = True) -> list[Job]:
    n = len(suite.tasks)
    return [Job(suite.name, suite.tasks[i % n].name, seed0 + i, noise, physics_hz, turn)
            for i in range(episodes)]


_MODELS: dict = {}


def _model(physics_hz: int):
    """This process's model at `physics_hz` (built once)."""
    if physics_hz not in _MODELS:
        from .scene import build_model
        _MODELS[physics_hz] = build_model(physics_hz)
    return _MODELS[physics_hz]


def run_job(job: Job) -> dict:
    """One episode, no rendering: {suite, task, seed, success, steps, attempts, sim_s, wall_s}."""
    from .expert import Expert, ExpertParams
    from .rollout import NoiseParams, run_episode
    from .sim import TwinSim
    from .tasks import get_task
    started = time.perf_counter()
    task = get_task(job.task)
    sim = TwinSim(_model(job.physics_hz), task, job.seed)
    result = run_episode(sim, Expert(ExpertParams(turn=job.turn)),
                         max_sim_s=MAX_SIM_S_PER_STAGE * len(task.stages),
                         noise=NoiseParams() if job.noise else None)
    return {"suite": job.suite, "task": job.task, "seed": job.seed, "success": result.success,
            "steps": result.policy_steps, "attempts": result.attempts,
            "sim_s": round(result.sim_time_s, 2), "wall_s": round(time.perf_counter() - started, 2)}


def pool(workers: int):
    """A spawn pool (MuJoCo and EGL do not survive fork); None for one worker."""
    if workers <= 1:
        return None
    return mp.get_context("spawn").Pool(workers, maxtasksperchild=None)


def evaluate(suite_name: str, episodes: int, workers: int = 2, seed0: int = 0,
             noise: bool = False, progress=None, physics_hz: int = PHYSICS_HZ,
             turn: bool = True) -> dict:
    """{"suites": {NAME: {"success_rate", "episodes", "failures": [...], ...}}, "wall_s"}."""
    suites = resolve_suites(suite_name)
    jobs = [j for s in suites for j in suite_jobs(s, episodes, seed0, noise, physics_hz, turn)]
    started = time.perf_counter()
    p = pool(workers)
    try:
        results = []
        for r in (p.imap_unordered(run_job, jobs) if p else map(run_job, jobs)):
            results.append(r)
            if progress:
                progress(r)
    finally:
        if p:
            p.close()
            p.join()
    wall = time.perf_counter() - started
    out = {}
    for s in suites:
        mine = [r for r in results if r["suite"] == s.name]
        ok = sum(r["success"] for r in mine)
        out[s.name] = {"success_rate": round(ok / max(1, len(mine)), 4), "episodes": len(mine),
                       "mean_sim_s": round(sum(r["sim_s"] for r in mine) / max(1, len(mine)), 2),
                       "failures": sorted(f"{r['task']}@{r['seed']}" for r in mine
                                          if not r["success"])}
    sim_s = sum(r["sim_s"] for r in results)
    return {"suites": out, "wall_s": round(wall, 1), "realtime_factor": round(sim_s / wall, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_twin.evaluate")
    parser.add_argument("--suite", default="all")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", action="store_true")
    parser.add_argument("--physics-hz", type=int, default=PHYSICS_HZ)
    from agent.commands.twin_cmd import NO_TURN_HELP
    parser.add_argument("--no-turn", action="store_true", help=NO_TURN_HELP)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    from .serve import choose_gl
    choose_gl()
    report = evaluate(args.suite, args.episodes, args.workers, args.seed, args.noise,
                      physics_hz=args.physics_hz, turn=not args.no_turn)
    print(json.dumps(report, indent=None if args.json else 2))
    return 0 if all(s["success_rate"] >= 0.95 for s in report["suites"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
