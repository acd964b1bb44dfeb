"""Suites x modes -> jobs: one `run_agent` per (mode, task), with ports, robot name and run
directory of its own, and the evaluation's safety settings written into its config."""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
MAIN_SUITES: tuple[str, ...] = ("twin-spatial", "twin-object", "twin-goal", "twin-long")
OOD_SUITE = "twin-ood"
# Stages per task where a suite's tasks have more than one (sim_twin/suites.py; the agent does
# not import sim_twin, and a test checks the two agree): the step budget is per stage.
SUITE_STAGES: dict[str, int] = {"twin-long": 2}
# The paper's Table 1 rows, in its order, plus fast-exact (beyond the paper).
TABLE1_MODES: tuple[str, ...] = ("ecot", "ecot-5step", "ecot-async", "ecot-quant", "fast",
                                 "fast-async", "fast-exact")
# Startup of one job (workers healthy, model loaded) and the reset between episodes, seconds:
# measured on 2 busy cores with the twin checkpoint; used for the estimate only.
STARTUP_S, BETWEEN_S = 25.0, 3.0


def default_checkpoint() -> str:
    """The shipped twin-v4 checkpoint when it is there, else `twin` (policy.model's resolution)."""
    from agent.reasoner.checkpoints import SHIPPED_TWIN
    return str(SHIPPED_TWIN) if (SHIPPED_TWIN / "config.json").is_file() else "twin"


@dataclass(frozen=True)
class EvalSettings:
    checkpoint: str = "twin"        # policy.model: a checkpoint directory, `twin` or `tiny`
    engine: str = "transformers"
    episodes: int = 3               # per suite, spread over its tasks (episode i: task i mod n)
    # An episode's budget is in policy steps, as LIBERO's: a slow mode gets as many moves as a
    # fast one. 150 a stage: the demonstrations take 65-70 steps a stage (91 at most).
    max_steps_per_stage: int = 150
    # The wall-clock cap per episode on top (0: 2 s per allowed step, what plain ECoT needs on
    # 2 busy cores with room to spare).
    max_duration_s: float = 0.0
    seed: int = 0                   # seed of a task's first episode (training seeds start at 1000)
    # The safety ladder for the evaluation: plain ECoT on a CPU takes longer per step than the
    # default 0.5 s action TTL; every mode gets the same values, and the report prints them.
    action_ttl_s: float = 1.5       # policy.action_ttl_s and safety.max_action_ttl_s
    stop_after_s: float = 1.9       # safety.stop_after_s (franka-node's own stop is 2 s)
    rate_hz: float = 5.0
    settle_s: float | None = None   # policy.settle_s for every mode (None: the base config's)
    stage_confirm_steps: int | None = None  # policy.stage_confirm_steps (None: the base config's)
    hand: str | None = None         # policy.hand for every mode (None: the base config's)
    layout_memory_frames: int | None = None  # policy.layout_memory_frames (None: the base's)
    hand_hold_steps: int | None = None  # policy.hand_hold_steps (None: the base config's)
    heads_shift_px: int | None = None  # policy.heads_shift_px (None: the base config's)
    logger: bool = True             # record MCAP like a real run
    # The twin's depth stream (camera.depth). The twin policy reads color only; depth at 15 fps
    # costs the twin's renderer, the bus and the logger's compression CPU the policy would use.
    camera_depth: bool = False
    base_config: str = str(ROOT / "configs" / "sim.yaml")


@dataclass(frozen=True)
class Job:
    mode: str
    suite: str
    task: str
    episodes: int
    seed: int
    group: str = "table1"           # table1 | ablation | ood
    label: str = ""                 # the ablation row

    @property
    def name(self) -> str:
        return f"{self.group}-{self.mode}-{self.task.replace('/', '-')}"


def list_tasks(timeout_s: float = 120.0) -> dict[str, dict[str, str]]:
    """{suite: {task: instruction}} from the twin's registry (`ecot-agent twin tasks --json`),
    asked in a subprocess: the agent does not import sim_twin."""
    out = subprocess.run([sys.executable, "-m", "agent.cli", "twin", "tasks", "--json"],
                         capture_output=True, text=True, timeout=timeout_s, cwd=ROOT, check=True)
    return json.loads(out.stdout)


def spread(tasks: list[str], episodes: int) -> list[tuple[str, int]]:
    """Episode i of a suite runs task i mod n: (task, count) for the tasks that get any."""
    counts = [(episodes // len(tasks)) + (1 if i < episodes % len(tasks) else 0)
              for i in range(len(tasks))]
    return [(t, c) for t, c in zip(tasks, counts) if c > 0]


def make_jobs(registry: dict, suites: list[str], modes: list[str], s: EvalSettings,
              group: str = "table1", labels: dict[str, str] | None = None) -> list[Job]:
    jobs = []
    for mode in modes:
        for suite in suites:
            if suite not in registry:
                raise ValueError(f"unknown suite {suite!r}; choose from {sorted(registry)}")
            tasks = sorted(registry[suite])
            random.Random(f"{suite}/{s.seed}").shuffle(tasks)  # few episodes: not always the same tasks
            for task, count in spread(tasks, s.episodes):
                jobs.append(Job(mode, suite, task, count, s.seed, group,
                                (labels or {}).get(mode, "")))
    return jobs


def split_reused(jobs: list[Job], extra: list[Job]) -> tuple[list[Job], list[Job]]:
    """(the jobs of `extra` to run, those `jobs` already run): a job is the same run when its
    mode, task, episode count and seed are (the ablation's `ecot` and `fast` rows, when Table 1
    runs those modes on the ablation's suite)."""
    have = {_run_key(j) for j in jobs}
    return ([j for j in extra if _run_key(j) not in have],
            [j for j in extra if _run_key(j) in have])


def reuse_results(results: list[dict], reused: list[Job]) -> list[dict]:
    """The results of `reused` (split_reused), copied from the runs that made them, under the
    reused job's group and label."""
    by_key = {(r["mode"], r["suite"], r["task"]): r for r in results if r["group"] == "table1"}
    return [dict(by_key[(j.mode, j.suite, j.task)], group=j.group, label=j.label, reused=True)
            for j in reused]


def _run_key(j: Job) -> tuple:
    return (j.mode, j.suite, j.task, j.episodes, j.seed)


def max_steps(suite: str, s: EvalSettings) -> int:
    return s.max_steps_per_stage * SUITE_STAGES.get(suite, 1)


def max_duration_s(suite: str, s: EvalSettings) -> float:
    return s.max_duration_s or 2.0 * max_steps(suite, s)


def estimate_s(jobs: list[Job], s: EvalSettings, parallel: int) -> tuple[float, float]:
    """(typical, worst) wall seconds: startup per job + episodes (typical: half the limit)."""
    typical = sum(STARTUP_S + j.episodes * (0.5 * max_duration_s(j.suite, s) + BETWEEN_S)
                  for j in jobs)
    worst = sum(STARTUP_S + j.episodes * (max_duration_s(j.suite, s) + BETWEEN_S) for j in jobs)
    return typical / parallel, worst / parallel


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def write_job_config(job: Job, s: EvalSettings, job_dir: Path) -> Path:
    """The job's run config: the base config with its own ports, robot name and run directory."""
    cfg = yaml.safe_load(Path(s.base_config).read_text())
    model = s.checkpoint if s.checkpoint in ("twin", "tiny") else str(Path(s.checkpoint).resolve())
    cfg["robot"] = f"ev{os.getpid()}x{free_port()}"
    cfg["bus"]["anchor"] = f"tcp/127.0.0.1:{free_port()}"
    cfg["arm"]["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
    cfg["twin"].update(task=job.task, seed=job.seed)
    cfg.setdefault("camera", {})["depth"] = s.camera_depth
    cfg["policy"] = dict(cfg.get("policy", {}), kind="reasoner", mode=job.mode, model=model,
                         engine=s.engine, rate_hz=s.rate_hz, action_ttl_s=s.action_ttl_s)
    if s.settle_s is not None:
        cfg["policy"]["settle_s"] = s.settle_s
    if s.stage_confirm_steps is not None:
        cfg["policy"]["stage_confirm_steps"] = s.stage_confirm_steps
    if s.hand is not None:
        cfg["policy"]["hand"] = s.hand
    if s.layout_memory_frames is not None:
        cfg["policy"]["layout_memory_frames"] = s.layout_memory_frames
    if s.hand_hold_steps is not None:
        cfg["policy"]["hand_hold_steps"] = s.hand_hold_steps
    if s.heads_shift_px is not None:
        cfg["policy"]["heads_shift_px"] = s.heads_shift_px
    cfg.setdefault("safety", {}).update(max_action_ttl_s=s.action_ttl_s,
                                        stop_after_s=s.stop_after_s)
    cfg.setdefault("executor", {})["arm_on_start"] = True
    cfg["logger"] = dict(cfg.get("logger", {}), dir=str(job_dir / "runs"), enabled=s.logger)
    cfg["episodes"] = dict(cfg.get("episodes", {}), count=job.episodes,
                           max_duration_s=max_duration_s(job.suite, s),
                           max_steps=max_steps(job.suite, s))
    job_dir.mkdir(parents=True, exist_ok=True)
    path = job_dir / "config.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    from agent.config import load_config
    load_config(path)  # an invalid combination fails here, before any process starts
    return path
