"""The explicit registry of worker processes the supervisor runs, by health name.

Each entry is a module run as `python -m MODULE --config FILE`; the module declares the
liveliness token `ecot/<robot>/health/<name>` once it is ready.
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import AgentConfig


@dataclass(frozen=True)
class WorkerSpec:
    name: str      # health name: ecot/<robot>/health/<name>
    module: str    # python -m <module> --config FILE
    critical: bool  # the run cannot go on without it (restarted with backoff meanwhile)


def workers_for(cfg: AgentConfig) -> list[WorkerSpec]:
    """The workers of a run, in start order (stopped in reverse)."""
    specs = []
    if cfg.mode == "sim":
        specs.append(WorkerSpec("twin", "sim_twin.serve", True))
    else:
        specs.append(WorkerSpec("camera", "drivers.camera_worker", True))
    if cfg.logger.enabled:
        specs.append(WorkerSpec("logger", "agent.logger", False))
    specs.append(WorkerSpec("executor", "agent.executor", True))
    policy = "sim_twin.expert_worker" if cfg.policy.kind == "expert" else "agent.reasoner.worker"
    specs.append(WorkerSpec("policy", policy, True))
    return specs
