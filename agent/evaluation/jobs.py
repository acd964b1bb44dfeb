"""Runs jobs as subprocesses (`agent.evaluation.job`), at most `parallel` at once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from .plan import ROOT, EvalSettings, Job, max_duration_s, write_job_config


def job_timeout_s(job: Job, s: EvalSettings) -> float:
    return 120.0 + job.episodes * (max_duration_s(job.suite, s) + 20.0)


def run_jobs(jobs: list[Job], s: EvalSettings, work_dir: Path, parallel: int = 1,
             log=print) -> list[dict]:
    """Every job's result dict (`job.py`'s JSON plus the job's fields), in job order."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    pending = list(enumerate(jobs))
    running: dict[int, tuple[subprocess.Popen, Path, float, object]] = {}
    results: dict[int, dict] = {}
    while pending or running:
        while pending and len(running) < parallel:
            i, job = pending.pop(0)
            jdir = work_dir / f"{i:03d}-{job.name}"
            cfg = write_job_config(job, s, jdir)
            errf = open(jdir / "stderr.log", "w")
            proc = subprocess.Popen([sys.executable, "-m", "agent.evaluation.job", "--config",
                                     str(cfg), "--out", str(jdir / "result.json")], cwd=ROOT,
                                    env=env, stdout=errf, stderr=subprocess.STDOUT,
                                    start_new_session=True)
            running[i] = (proc, jdir, time.monotonic(), errf)
        time.sleep(0.5)
        for i in list(running):
            proc, jdir, t0, errf = running[i]
            if proc.poll() is None and time.monotonic() - t0 > job_timeout_s(jobs[i], s):
                proc.send_signal(signal.SIGTERM)  # the job stops its run in order
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
            if proc.poll() is None:
                continue
            errf.close()
            del running[i]
            results[i] = _read(jobs[i], jdir, proc.returncode)
            r = results[i]
            ok = sum(bool(e.get("success")) for e in r["episodes"])
            applied = sum(int(e.get("actions_applied", 0)) for e in r["episodes"])
            log(f"  [{len(results)}/{len(jobs)}] {jobs[i].mode:<18} {jobs[i].task:<40} "
                f"{ok}/{len(r['episodes'])} succeeded, {len(r['steps'])} steps "
                f"({applied} applied), "
                f"{r.get('wall_s', 0):.0f} s" + (f"  ERROR {r['error']}" if r.get("error") else ""))
    return [results[i] for i in range(len(jobs))]


def _read(job: Job, jdir: Path, rc: int) -> dict:
    try:
        r = json.loads((jdir / "result.json").read_text())
    except (OSError, ValueError):
        tail = (jdir / "stderr.log").read_text()[-400:] if (jdir / "stderr.log").exists() else ""
        r = {"episodes": [], "steps": [], "error": f"job exited {rc} without a result: {tail}"}
    r.update(mode=job.mode, suite=job.suite, task=job.task, group=job.group, label=job.label,
             job_dir=str(jdir))
    return r
