"""`EpisodeRunner`: one episode on the bus, in the supervisor process.

Sequence: reset the twin (sim) → `EpisodeEvent(start)` → arm (sim: the supervisor is the
operator; real: a person runs `ecot-agent arm`) → `Instruction` → wait for success, the time
or step limit, or a stop → disarm → `EpisodeEvent(end)`.

Per episode it counts the policy's actions (`steps`), the ones the executor moved on
(`applied`: a `move` Command carrying the action) and the ones already older than their TTL
when the policy published them (`late`: the policy's step took longer than the action may
live, so no executor may apply it). A slow policy's episode can run its whole step budget
while applying a fraction of it; these counts say so.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..bus.keys import Keys
from ..bus.messages import (Action, Command, EpisodeEvent, ExecutorStatus, Instruction, Trace,
                            TwinState, now_ns)
from ..bus.query import QueryError, query_json
from ..bus.session import Bus
from ..config import AgentConfig

log = logging.getLogger("ecot.supervisor")

# Sim: after a silence stop the supervisor (the operator) arms again, at most once a second;
# a refused re-arm (the node still stopping the last session, ~0.3-1 s) is retried sooner: an
# action captured after the stop and arriving before the re-arm is lost, and the next one
# captured before it is ignored (a safety rule), so every retry period costs actions.
REARM_EVERY_S = 1.0
REARM_RETRY_S = 0.2
# After the step limit's last action, the time it gets to take effect before the episode ends,
# on top of one policy period (its motion): its success still counts.
STEP_LIMIT_GRACE_S = 0.15
ARM_RETRY_S = 3.0  # how long the sim supervisor keeps asking the executor to arm


class EpisodeError(RuntimeError):
    """An episode could not be run (the twin did not reset, the arm would not arm)."""


@dataclass
class EpisodeResult:
    index: int
    episode_id: str
    task: str
    instruction: str
    success: bool | None
    steps: int
    duration_s: float
    mcap: str
    rearmed: int = 0
    end_reason: str = ""
    applied: int = 0  # actions the executor moved on
    late: int = 0     # actions older than their TTL when published: never applicable

    def to_json(self) -> dict:
        return {"task": self.task, "instruction": self.instruction, "success": self.success,
                "steps": self.steps, "duration_s": round(self.duration_s, 3), "mcap": self.mcap,
                "episode_id": self.episode_id, "end_reason": self.end_reason,
                "actions_applied": self.applied, "actions_late": self.late,
                "rearmed": self.rearmed}


class EpisodeRunner:
    def __init__(self, cfg: AgentConfig, bus: Bus, keys: Keys, run_dir: Path, health,
                 stopping: threading.Event, on_tick=None, on_trace=None):
        self.cfg, self.bus, self.keys, self.run_dir = cfg, bus, keys, run_dir
        self.health, self.stopping, self.on_tick = health, stopping, on_tick
        self.on_trace = on_trace
        self._lock = threading.Lock()
        self._episode = ""
        self._steps = self._applied = self._late = 0
        self._last_applied_seq: int | None = None
        self._max_ttl_s = cfg.safety.max_action_ttl_s
        self._success = False
        self._executor_state = ""
        self._instruction_seq = 0
        self._instruction: Instruction | None = None  # the running episode's
        health.on_change(self._on_health)
        bus.subscribe(keys.action, Action, self._on_action)
        bus.subscribe(keys.executor_status, ExecutorStatus, self._on_status)
        bus.subscribe(keys.command, Command, self._on_command)
        if on_trace is not None:
            bus.subscribe(keys.trace, Trace, lambda m, k: on_trace(m)
                          if m.episode_id == self._episode else None)
        if cfg.mode == "sim":
            bus.subscribe(keys.twin_state, TwinState, self._on_twin)

    # -- bus callbacks -----------------------------------------------------------------------

    def _on_action(self, msg: Action, key: str) -> None:
        ttl_s = min(msg.ttl_s, self._max_ttl_s)
        late = (msg.t_ready_mono_ns - msg.t_capture_mono_ns) / 1e9 > ttl_s
        with self._lock:
            if msg.episode_id == self._episode:
                self._steps += 1
                self._late += late

    def _on_command(self, msg: Command, key: str) -> None:
        """A move on a new action counts it applied (an action is applied once; a restarted
        policy counts from 1 again, so the count is of changes, not of distinct numbers)."""
        if msg.kind != "move" or msg.action_seq < 0:
            return
        with self._lock:
            if msg.episode_id == self._episode and msg.action_seq != self._last_applied_seq:
                self._applied += 1
                self._last_applied_seq = msg.action_seq

    def _on_status(self, msg: ExecutorStatus, key: str) -> None:
        with self._lock:
            self._executor_state = msg.state

    def _on_twin(self, msg: TwinState, key: str) -> None:
        with self._lock:
            if msg.episode_id == self._episode and msg.success:
                self._success = True

    def _on_health(self, worker: str, alive: bool) -> None:
        """A restarted policy has missed the instruction: send it again (without a reset)."""
        with self._lock:
            current = self._instruction
        if worker == "policy" and alive and current is not None:
            self._instruction_seq += 1
            self.bus.publish(self.keys.instruction, Instruction(
                seq=self._instruction_seq, episode_id=current.episode_id, text=current.text,
                t_wall_ns=time.time_ns(), reset=False))
            log.info("policy is back: instruction sent again")

    # -- verbs -------------------------------------------------------------------------------

    def _reset_twin(self, episode_id: str, seed: int) -> tuple[str, str]:
        body = {"episode_id": episode_id, "seed": seed, "task": self.cfg.twin.task}
        try:
            reply = query_json(self.bus.session, self.keys.twin_reset, body, timeout_s=10.0)
        except QueryError as e:
            raise EpisodeError(f"the twin did not reset: {e}") from None
        if not reply.get("ok"):
            raise EpisodeError(f"the twin refused the reset: {reply.get('error')}")
        return str(reply.get("task", self.cfg.twin.task)), str(reply.get("instruction", ""))

    def arm(self) -> str:
        """'' when armed, else the reason."""
        try:
            reply = query_json(self.bus.session, self.keys.executor_cmd("arm"),
                               {"confirmed": True, "source": "supervisor (sim)"}, timeout_s=15.0)
        except QueryError as e:
            return str(e)
        return "" if reply.get("ok") else str(reply.get("error"))

    def disarm(self, reason: str) -> None:
        try:
            query_json(self.bus.session, self.keys.executor_cmd("disarm"), {"reason": reason},
                       timeout_s=15.0)
        except QueryError as e:
            log.warning("disarm: %s", e)

    # -- one episode -------------------------------------------------------------------------

    def run(self, index: int, run_id: str) -> EpisodeResult:
        cfg = self.cfg
        episode_id = f"{run_id}-ep{index:03d}"
        task, instruction = cfg.twin.task, cfg.episodes.instruction
        if cfg.mode == "sim":
            task, twin_instruction = self._reset_twin(episode_id, cfg.twin.seed + index)
            instruction = instruction or twin_instruction
        if not instruction:
            raise EpisodeError("no instruction: set episodes.instruction in the config")
        mcap = self.run_dir / f"{episode_id}.mcap"
        with self._lock:
            self._episode, self._steps, self._success = episode_id, 0, False
            self._applied = self._late = 0
            self._last_applied_seq = None
        _, wall = now_ns()
        self.bus.publish(self.keys.episode, EpisodeEvent(
            episode_id=episode_id, index=index, event="start", task=task, instruction=instruction,
            t_wall_ns=wall, meta={"mcap": str(mcap), "mode": cfg.policy.mode if
                                  cfg.policy.kind == "reasoner" else "expert",
                                  "policy": cfg.policy.kind, "model": cfg.policy.model}))
        time.sleep(0.2)  # the logger opens the file, the executor learns the episode id
        rearmed = self._arm_for_episode()
        self._instruction_seq += 1
        msg = Instruction(seq=self._instruction_seq, episode_id=episode_id, text=instruction,
                          t_wall_ns=wall)
        with self._lock:
            self._instruction = msg
        self.bus.publish(self.keys.instruction, msg)
        t0 = time.monotonic()
        reason, rearmed = self._wait_episode(t0, rearmed)
        duration = time.monotonic() - t0
        with self._lock:
            self._instruction = None
        self.disarm(f"episode {reason}")
        with self._lock:
            success, steps = (self._success if cfg.mode == "sim" else None), self._steps
            applied, late = self._applied, self._late
            self._episode = ""  # late actions and traces belong to no episode
        _, wall = now_ns()
        self.bus.publish(self.keys.episode, EpisodeEvent(
            episode_id=episode_id, index=index, event="end", task=task, instruction=instruction,
            t_wall_ns=wall, success=bool(success), duration_s=duration, steps=steps,
            meta={"mcap": str(mcap), "end_reason": reason, "actions_applied": applied,
                  "actions_late": late}))
        return EpisodeResult(index, episode_id, task, instruction, success, steps, duration,
                             str(mcap), rearmed, reason, applied, late)

    def _arm_for_episode(self) -> int:
        if not self.cfg.executor.arm_on_start:
            log.warning("waiting for the operator to arm: run `ecot-agent arm --config ...`")
            return 0
        deadline = time.monotonic() + ARM_RETRY_S
        while True:  # a refusal for a passing reason (a state gap after the reset) is retried
            error = self.arm()
            if not error:
                return 0
            if time.monotonic() > deadline or self.stopping.is_set():
                raise EpisodeError(f"the executor would not arm: {error}")
            log.info("arming refused (%s); retrying", error)
            time.sleep(0.2)

    def _wait_episode(self, t0: float, rearmed: int) -> tuple[str, int]:
        limit, max_steps = self.cfg.episodes.max_duration_s, self.cfg.episodes.max_steps
        grace_s = STEP_LIMIT_GRACE_S + 1.0 / self.cfg.policy.rate_hz
        next_arm, t_last_step, refused = time.monotonic() + REARM_EVERY_S, None, ""
        while not self.stopping.is_set():
            now = time.monotonic()
            with self._lock:
                success, state, steps = self._success, self._executor_state, self._steps
            if self.on_tick is not None:
                self.on_tick(now - t0, steps)
            if success:
                return "succeeded", rearmed
            if now - t0 > limit:
                return "timed out", rearmed
            if max_steps and steps >= max_steps:
                t_last_step = now if t_last_step is None else t_last_step
                if now - t_last_step > grace_s:
                    return "step limit", rearmed
            if (self.cfg.executor.arm_on_start and state in ("stopped", "disarmed")
                    and now >= next_arm and self.health.alive("policy")
                    and self.health.alive("executor")):
                error = self.arm()
                if not error:
                    rearmed += 1
                    next_arm, refused = time.monotonic() + REARM_EVERY_S, ""
                    log.info("re-armed the executor after a stop (sim)")
                else:
                    next_arm = time.monotonic() + REARM_RETRY_S
                    if error != refused:
                        log.info("re-arm refused (%s); retrying every %.1f s", error,
                                 REARM_RETRY_S)
                    refused = error
            time.sleep(0.05)
        return "stopped by the operator", rearmed
