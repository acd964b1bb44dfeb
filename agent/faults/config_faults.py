"""Bad configs: an out-of-range limit must be refused before anything moves. Both
`ecot-agent config check` and `ecot-agent run` must exit non-zero with one error line, and the
run must not start a single worker (no run directory, no pids.json)."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from .measure import FaultResult
from .rig import ROOT, agent_cmd, agent_env, make_config

# name -> config sections with one out-of-range value each
BAD_CONFIGS = {
    "speed_above_iso": {"safety": {"max_speed_mps": 0.5}},
    "workspace_empty": {"safety": {"workspace_min_m": [0.8, -0.4, 0.005],
                                   "workspace_max_m": [0.25, 0.4, 0.6]}},
    "ttl_above_stop": {"safety": {"max_action_ttl_s": 1.5}},
    "executor_too_fast": {"executor": {"max_velocity_mps": 1.0}},
    "accel_above_twin_budget": {"safety": {"max_accel_mps2": 3.0}},
}


def _one_line(stderr: str) -> str:
    """The single `ecot-agent: error` line, or '' when there is none or more than one, or a
    traceback."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("ecot-agent: error")]
    return errors[0] if len(errors) == 1 and len(lines) == 1 and "Traceback" not in stderr else ""


def check_bad_config(work_dir: Path, name: str, sections: dict) -> FaultResult:
    cfg = make_config(work_dir / name, **sections)
    runs = Path(work_dir / name / "runs")
    problems = []
    check = subprocess.run(agent_cmd("config", "check", str(cfg)), capture_output=True, text=True,
                           env=agent_env(), cwd=ROOT, timeout=60)
    if check.returncode == 0 or not _one_line(check.stderr):
        problems.append(f"config check: exit {check.returncode}, stderr {check.stderr.strip()!r}")
    t0 = time.monotonic_ns()
    run = subprocess.run(agent_cmd("run", "--config", str(cfg)), capture_output=True, text=True,
                         env=agent_env(), cwd=ROOT, timeout=120)
    ms = (time.monotonic_ns() - t0) / 1e6
    line = _one_line(run.stderr)
    if run.returncode == 0 or not line:
        problems.append(f"run: exit {run.returncode}, stderr {run.stderr.strip()[-300:]!r}")
    if runs.exists() and any(runs.iterdir()):
        problems.append(f"run started anyway: {sorted(p.name for p in runs.iterdir())}")
    outcome = "unsafe" if problems else "stopped"
    detail = "; ".join(problems) if problems else line.removeprefix("ecot-agent: error: ")
    return FaultResult(f"bad_config_{name}", ms, None, 0.0, outcome,
                       "ecot-agent run exit code", logged=bool(line), detail=detail)
