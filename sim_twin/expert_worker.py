"""`python -m sim_twin.expert_worker --config FILE`: the scripted expert as the policy worker.

Reads the twin's privileged `TwinState`, the newest color `Frame` (only for its seq and capture
stamps, so latency spans line up with a real reasoner's) and `Instruction`s; at
`policy.rate_hz` publishes `Action`s (source "expert") for the latest instruction's episode.
Nothing is published before an instruction, nor while the twin's state belongs to another
episode (the reset has not landed yet) or is older than the action's time-to-live.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

from agent.bus.messages import Action, Frame, Instruction, TwinState, now_ns
from agent.worker import WorkerContext, run_worker

from .expert import Expert

log = logging.getLogger("sim_twin.expert")


class Latest:
    """The newest message of a subscription, swapped under a lock."""

    def __init__(self):
        self._lock, self._value = threading.Lock(), None

    def __call__(self, msg, key=None) -> None:
        with self._lock:
            self._value = msg

    def get(self):
        with self._lock:
            return self._value


class ExpertPolicy:
    """One decision per tick: the Action to publish, or None."""

    def __init__(self, ttl_s: float, expert: Expert | None = None):
        self.expert, self.ttl_s = expert or Expert(), ttl_s
        self.seq, self._episode = 0, None

    def decide(self, instruction: Instruction | None, state: TwinState | None,
               frame: Frame | None) -> Action | None:
        if instruction is None or state is None:
            return None
        if state.episode_id not in ("", instruction.episode_id):
            return None
        if (time.monotonic_ns() - state.t_mono_ns) * 1e-9 > self.ttl_s:
            return None
        if self._episode != (instruction.episode_id, instruction.seq):
            if instruction.reset or self._episode is None or self._episode[0] != instruction.episode_id:
                self.expert.reset()
            self._episode = (instruction.episode_id, instruction.seq)
        t_start = time.monotonic_ns()
        delta = self.expert.act(state)
        t_ready_mono, t_ready_wall = now_ns()
        self.seq += 1
        return Action(
            seq=self.seq, episode_id=instruction.episode_id,
            frame_seq=frame.seq if frame is not None else -1,
            delta=tuple(float(v) for v in delta),
            t_capture_mono_ns=frame.t_capture_mono_ns if frame is not None else state.t_mono_ns,
            t_capture_wall_ns=frame.t_capture_wall_ns if frame is not None else 0,
            t_start_mono_ns=t_start, t_ready_mono_ns=t_ready_mono, t_ready_wall_ns=t_ready_wall,
            ttl_s=self.ttl_s, source="expert", infer_ms=(t_ready_mono - t_start) * 1e-6)


def body(ctx: WorkerContext) -> None:
    keys, bus = ctx.keys, ctx.bus
    instruction, state, frame = Latest(), Latest(), Latest()
    bus.subscribe(keys.instruction, Instruction, instruction)
    bus.subscribe(keys.twin_state, TwinState, state)
    bus.subscribe(keys.camera("color"), Frame, frame)
    policy = ExpertPolicy(ctx.cfg.policy.action_ttl_s)
    ctx.ready()
    period = 1.0 / ctx.cfg.policy.rate_hz
    next_at = time.monotonic()
    while not ctx.stopping.wait(max(0.0, next_at - time.monotonic())):
        next_at = max(next_at + period, time.monotonic())
        action = policy.decide(instruction.get(), state.get(), frame.get())
        if action is not None:
            bus.publish(keys.action, action)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_twin.expert_worker")
    parser.add_argument("--config", required=True)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    return run_worker("policy", args.config, body)


if __name__ == "__main__":
    raise SystemExit(main())
