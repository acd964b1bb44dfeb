"""The reasoning worker process: newest frame + instruction in, Action and Trace out.

    python -m agent.reasoner.worker --config FILE

Zenoh callbacks only store the newest color Frame and the Instruction; inference runs on its
own thread, always on the newest frame (older ones are dropped, never queued), at most
`policy.rate_hz` times a second, and skips a frame already older than `policy.action_ttl_s`.
A new Instruction with `reset=True` or a new episode id clears the cached reasoning.
A policy that takes the arm's state (`proprio_dims`) gets the executor's reported state nearest
the frame's capture; a frame with none within `ARM_STATE_MAX_GAP_NS` is skipped (counted), so the
executor's TTL holds the arm until the state is back.
With the orientation held (`policy.rotation`; a position-only checkpoint by default), each
action's rotation is the step from the newest reported orientation back to the ready pose's
(agent/reasoner/orientation.py); with no report within `ARM_STATE_MAX_GAP_NS`, no turn.
With `policy.settle_s` > 0, a step acts only on a frame captured at least that long after the
previous action was published (the arm has moved on it); 0 (the default): the newest at once.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time

from ..bus.messages import Action, ExecutorStatus, Frame, Instruction, Trace, now_ns
from ..worker import WorkerContext, run_worker
from . import ecot
from .frames import Latest, to_rgb224
from .handmove import hand_from_move
from .orientation import held, holds
from .proprio import StateHistory, proprio_from

log = logging.getLogger("ecot.reasoner.worker")

# A frame received longer ago than this has waited for the worker (through an inference or the
# rate wait): the worker takes the next one instead.
FRESH_FRAME_NS = 5_000_000
# The executor reports the arm's state at 10 Hz: a frame's nearest report is at most ~50 ms away;
# none within this means the executor is not reporting.
ARM_STATE_MAX_GAP_NS = 250_000_000


class PolicyLoop:
    """Inference thread: rate-limited, newest frame only, never blocks the bus callbacks."""

    def __init__(self, ctx: WorkerContext, reasoner):
        self.ctx, self.reasoner = ctx, reasoner
        self.hold = holds(ctx.cfg.policy.rotation, reasoner.position_only)
        self.hand_from_move = ctx.cfg.policy.hand == "move"
        self.hands_set = 0  # actions whose hand MOVE changed
        self.hands_held = 0  # actions whose hand the hand hold kept, past episodes (handhold.py)
        self.frames, self.instruction = Latest(), Latest()
        self.period_ns = int(1e9 / ctx.cfg.policy.rate_hz)
        self.frame_wait_s = 1.5 / ctx.cfg.camera.fps
        self.ttl_s = ctx.cfg.policy.action_ttl_s
        self.settle_ns = int(ctx.cfg.policy.settle_s * 1e9)
        self.last_ready_ns = 0  # when the newest action was published
        self.mode = ctx.cfg.policy.mode
        self.action_seq = self.trace_seq = 0
        self.stale_drops = self.errors = self.no_arm_state = self.bad_arm_state = 0
        self.arm_states = StateHistory()
        self.no_orientation = 0
        self._orientation = None  # (t_mono_ns, quaternion xyzw): the newest reported
        self._episode, self._t, self._instr_version = None, 0, 0
        self._thread = threading.Thread(target=self._run, name="policy-infer", daemon=True)

    def on_frame(self, msg: Frame, key: str) -> None:
        if msg.encoding in ("jpeg", "rgb8"):
            self.frames.put((msg, time.monotonic_ns()))

    def on_instruction(self, msg: Instruction, key: str) -> None:
        self.instruction.put(msg)

    def on_status(self, msg: ExecutorStatus, key: str) -> None:
        """The arm's measured state, for a policy that takes it, and its newest orientation,
        for a held rotation; a report without a usable pose (no arm connected yet) is counted
        and left out."""
        if self.hold and len(msg.ee_pose) >= 7:
            self._orientation = (msg.t_mono_ns, tuple(msg.ee_pose[3:7]))
        if not self.reasoner.proprio_dims:
            return
        try:
            self.arm_states.put(msg.t_mono_ns, proprio_from(msg.ee_pose[:3], msg.gripper_width_m))
        except ValueError:
            self.bad_arm_state += 1

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)

    def _fresh_frame(self, seen: int):
        """The frame to act on, and its version: the newest, unless it arrived more than
        FRESH_FRAME_NS ago (it waited through the last inference or the rate wait); then the
        next one, if it comes within a camera period and a half. An action computed on a
        newer image is a more current action, for at most one camera period of idle time."""
        (frame, t_recv), version = self.frames.take(seen, 0)  # _run saw one newer than `seen`
        if time.monotonic_ns() - t_recv > FRESH_FRAME_NS:
            got = self.frames.take(version, self.frame_wait_s)
            if got is not None:
                (frame, _), version = got
        return frame, version

    def _run(self) -> None:
        seen, next_ns = 0, 0
        while not self.ctx.stopping.is_set():
            if self.frames.take(seen, 0.1) is None:
                continue
            wait_s = (next_ns - time.monotonic_ns()) / 1e9
            if wait_s > 0 and self.ctx.stopping.wait(wait_s):
                break
            frame, seen = self._fresh_frame(seen)
            if self.settle_ns and frame.t_capture_mono_ns < self.last_ready_ns + self.settle_ns:
                continue  # taken before the arm moved on the last action: the next (settle_s)
            instr = self._instruction()
            if instr is None:
                continue
            if (time.monotonic_ns() - frame.t_capture_mono_ns) / 1e9 > self.ttl_s:
                self.stale_drops += 1
                continue
            proprio = None
            if self.reasoner.proprio_dims:
                proprio = self.arm_states.at(frame.t_capture_mono_ns, ARM_STATE_MAX_GAP_NS)
                if proprio is None:
                    self.no_arm_state += 1
                    if self.no_arm_state in (1, 10, 100) or self.no_arm_state % 1000 == 0:
                        log.warning("policy: no arm state within %d ms of frame %d (%d frames "
                                    "skipped so far): the policy takes the arm's state; is "
                                    "the executor reporting?", ARM_STATE_MAX_GAP_NS // 1_000_000,
                                    frame.seq, self.no_arm_state)
                    continue
            # A fixed schedule: a step that waited for its frame does not push the next one back.
            next_ns = max(next_ns + self.period_ns, time.monotonic_ns())
            try:
                self._infer(frame, instr, proprio)
            except Exception:  # a bad frame or an engine error: count, log, keep serving
                self.errors += 1
                log.exception("policy: inference failed (%d so far)", self.errors)
            # The next frame comes after the arm has moved on this action (`policy.settle_s`).
            next_ns = max(next_ns, self.last_ready_ns + self.settle_ns)

    def _instruction(self):
        got = self.instruction.take(self._instr_version, 0)
        if got is not None:
            instr, self._instr_version = got
            if instr.reset or instr.episode_id != self._episode:
                self.hands_held += self.reasoner.hand_hold.held_steps
                self.reasoner.reset()
                self._t = 0
                log.info("policy: episode %s: %r (reasoning cache cleared)", instr.episode_id, instr.text)
            self._episode = instr.episode_id
        return self.instruction.peek()

    def _orientation_now(self):
        """The arm's newest reported orientation, or None (counted) if none is recent."""
        got = self._orientation
        if got is None or time.monotonic_ns() - got[0] > ARM_STATE_MAX_GAP_NS:
            self.no_orientation += 1
            return None
        return got[1]

    def _infer(self, frame: Frame, instr: Instruction, proprio=None) -> None:
        t_start = time.monotonic_ns()
        rgb = to_rgb224(frame.encoding, frame.data, frame.width, frame.height)
        delta, d = self.reasoner.decide(rgb, instr.text, self._t, proprio)
        if self.hold:
            delta = held(delta, self._orientation_now())
        if self.hand_from_move:
            decoded, delta = delta, hand_from_move(delta, self.reasoner.step_text(d, ecot.MOVE))
            self.hands_set += decoded[6] != delta[6]
        self._t += 1
        t_ready, t_ready_wall = now_ns()
        self.last_ready_ns = t_ready
        infer_ms = (t_ready - t_start) / 1e6
        self.action_seq += 1
        self.ctx.bus.publish(self.ctx.keys.action, Action(
            seq=self.action_seq, episode_id=instr.episode_id, frame_seq=frame.seq, delta=delta,
            t_capture_mono_ns=frame.t_capture_mono_ns, t_capture_wall_ns=frame.t_capture_wall_ns,
            t_start_mono_ns=t_start, t_ready_mono_ns=t_ready, t_ready_wall_ns=t_ready_wall,
            ttl_s=self.ttl_s, source=self.mode, infer_ms=infer_ms), express=True)
        self.trace_seq += 1
        text = self.reasoner.policy_text(d)
        self.ctx.bus.publish(self.ctx.keys.trace, Trace(
            seq=self.trace_seq, episode_id=instr.episode_id, frame_seq=frame.seq,
            action_seq=self.action_seq, mode=self.mode, text=text,
            steps=tuple(s.to_dict() for s in d.stats), t_start_mono_ns=t_start,
            t_ready_mono_ns=t_ready, t_ready_wall_ns=t_ready_wall))


def lower_priority(nice: int) -> None:
    """The calling thread, and every thread it starts from now on (the engine's, torch's), at
    `nice`; the bus's threads, started before, keep theirs (on Linux a nice value is per thread)."""
    if nice > 0:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError as e:  # never fatal: the worker runs, only less politely
            log.warning("policy: could not lower the model's CPU priority to nice %d (%s)",
                        nice, e.strerror or e)


def body(ctx: WorkerContext) -> None:
    from .runtime import build_reasoner, spec_from_config
    spec = spec_from_config(ctx.cfg)
    log.info("policy: loading %s (%s engine, mode %s, %s)", spec.model, spec.engine, spec.mode,
             spec.device)
    lower_priority(ctx.cfg.policy.cpu_nice)
    reasoner = build_reasoner(spec)
    try:
        loop = PolicyLoop(ctx, reasoner)
        ctx.bus.subscribe(ctx.keys.camera("color"), Frame, loop.on_frame)
        ctx.bus.subscribe(ctx.keys.instruction, Instruction, loop.on_instruction)
        if reasoner.proprio_dims or loop.hold:
            ctx.bus.subscribe(ctx.keys.executor_status, ExecutorStatus, loop.on_status)
        if loop.hold:
            log.info("policy: the hand's orientation is held (policy.rotation %s%s)",
                     ctx.cfg.policy.rotation, ", a position-only checkpoint"
                     if reasoner.position_only else "")
        if loop.hand_from_move:
            log.info("policy: the hand follows the trace's MOVE where it names it (policy.hand move)")
        if reasoner.hand_hold.hold_steps > 1:
            log.info("policy: a changed hand is kept for %d steps (policy.hand_hold_steps)",
                     reasoner.hand_hold.hold_steps)
        loop.start()
        ctx.ready()
        while not ctx.stopping.wait(0.2):
            pass
        loop.join(timeout_s=30)
        log.info("policy: stopped (%d actions, %d stale frames skipped, %d frames dropped, "
                 "%d errors, %d frames without an arm state, %d unusable arm states, %d held "
                 "actions without a recent orientation, %d hands set by MOVE, %d hands held)",
                 loop.action_seq, loop.stale_drops, loop.frames.dropped, loop.errors,
                 loop.no_arm_state, loop.bad_arm_state, loop.no_orientation, loop.hands_set,
                 loop.hands_held + reasoner.hand_hold.held_steps)
    finally:
        reasoner.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="The ECoT reasoning worker.")
    p.add_argument("--config", required=True, help="the run's YAML config")
    args = p.parse_args(argv)
    return run_worker("policy", args.config, body)


if __name__ == "__main__":
    raise SystemExit(main())
