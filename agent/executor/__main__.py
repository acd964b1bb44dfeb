"""The executor process: `python -m agent.executor --config FILE`.

Wires the `Executor` to the bus (actions, episodes, e-stop, the policy's liveliness, the
arm/disarm queryables) and to the arm, and runs the fixed-rate loop on one thread: every arm
call happens there, so queries are queued to it and answered when done.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import sys
import threading
import time
from collections import deque

import zenoh

from safety import Safety

from ..bus.messages import Action, EpisodeEvent, EStop, MessageError, decode
from ..worker import WorkerContext, run_worker, worker_argv
from .arm import ArmNotConnectedError, ArmSettings, FrankaArm
from .core import Executor

log = logging.getLogger("ecot.executor")

STATUS_PERIOD_NS = 100_000_000  # 10 Hz
# Between ticks the loop looks at the action ring this often: a new action is applied at once
# (an off-schedule tick) instead of waiting up to a period for the next one.
ACTION_POLL_NS = 1_000_000
# ...at most once between two scheduled ticks, and never sooner than this after the last tick:
# a flood of actions cannot take the loop over (it ticks at twice its rate at most).
MIN_TICK_GAP_NS = 5_000_000


def _arm_settings(cfg) -> ArmSettings:
    e = cfg.executor
    return ArmSettings(
        endpoint=cfg.arm.endpoint, name=cfg.arm.name, rate_hz=e.rate_hz,
        max_velocity_mps=e.max_velocity_mps, max_angular_velocity_radps=e.max_angular_velocity_radps,
        lead_m=e.lead_m, angular_lead_rad=e.angular_lead_rad, open_width_m=e.gripper_open_width_m,
        grasp_force_n=e.gripper_grasp_force_n, connect_timeout_s=cfg.arm.connect_timeout_s)


def set_realtime(priority: int) -> bool:
    """SCHED_FIFO at `priority` for the calling thread (the loop's), if the OS allows it.
    The loop's thread alone: Zenoh's receiving threads at RT priority would, under a flood of
    messages, take the cores from every other worker (tried: the policy's lease expired)."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        # pid 0 on Linux is the calling thread: Zenoh's and the callbacks' threads keep theirs.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        log.warning("executor: no real-time priority %d for the control loop (%s); running "
                    "unprioritised: grant LimitRTPRIO in the unit, or set "
                    "executor.realtime_priority: 0", priority, e.strerror or e)
        return False
    log.info("executor: control loop at SCHED_FIFO priority %d", priority)
    return True


def _connect(arm: FrankaArm, ctx: WorkerContext) -> bool:
    delay = 0.5
    while not ctx.stopping.is_set():
        try:
            arm.connect()
            return True
        except ArmNotConnectedError as e:
            log.warning("%s; retrying in %.1f s", e, delay)
            ctx.stopping.wait(delay)
            delay = min(delay * 2, 5.0)
    return False


class ExecutorProcess:
    def __init__(self, ctx: WorkerContext, arm: FrankaArm, executor: Executor):
        self.ctx, self.arm, self.ex = ctx, arm, executor
        self.requests: queue.Queue = queue.Queue()
        self.wake = threading.Event()  # cuts a tick's wait short (a lost policy)
        self.lateness_ns: deque = deque(maxlen=500)  # scheduled ticks: now - deadline
        self.lateness_log: list[int] | None = None  # every scheduled tick's, if a list (bench)
        keys, bus = ctx.keys, ctx.bus
        # Never block the control loop on a slow subscriber (a frozen logger): drop instead.
        self.pub_command = bus.publisher(keys.command, drop=True)
        self.pub_event = bus.publisher(keys.safety_event, drop=True)
        self.pub_status = bus.publisher(keys.executor_status, drop=True)

    def wire(self) -> None:
        keys, bus, ex = self.ctx.keys, self.ctx.bus, self.ex
        # Actions wait in a one-slot ring inside Zenoh (latest wins, no Python callback per
        # sample): the loop takes the newest each tick, so a flood costs the loop nothing.
        self._action_sub = bus.session.declare_subscriber(
            keys.action, zenoh.handlers.RingChannel(1))
        bus.subscribe(keys.episode, EpisodeEvent, self._on_episode)
        bus.subscribe(keys.estop, EStop, lambda m, k: ex.estop(m.reason, m.source))
        session = bus.session
        self._liveliness = session.liveliness().declare_subscriber(
            keys.health("policy"), self._on_policy_liveliness)
        self._queryables = [
            session.declare_queryable(keys.executor_cmd(verb), self._on_query(verb))
            for verb in ("arm", "disarm")]

    def _on_episode(self, msg: EpisodeEvent, key: str) -> None:
        if msg.event == "start":
            self.ex.set_episode(msg.episode_id)
        elif msg.event == "end":
            self.requests.put(("disarm", "episode ended", None))

    def _poll_action(self) -> bool:
        """Takes the newest action from the ring into the executor; True if there was one."""
        try:
            sample = self._action_sub.try_recv()
        except zenoh.ZError:  # the subscriber is closed: shutting down
            return False
        if sample is None:
            return False
        try:
            msg = decode(sample.payload.to_bytes(), Action)
        except MessageError as e:
            self.ctx.bus.count_malformed(self.ctx.keys.action, e)
            return False
        self.ex.offer(msg, time.monotonic_ns(), time.time_ns())
        return True

    def _on_policy_liveliness(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            log.warning("policy worker's liveliness lost: braking")
            self.ex.policy_lost()
            self.wake.set()  # act now, not at the next tick
        else:
            self.ex.policy_back()  # a new policy process numbers its actions from 1 again

    def _on_query(self, verb):
        def handler(query):
            try:
                body = json.loads(query.payload.to_bytes()) if query.payload is not None else {}
                if not isinstance(body, dict):
                    raise ValueError("expected a JSON object")
            except ValueError as e:
                query.reply(query.key_expr, json.dumps({"ok": False, "error": f"bad request: {e}"}))
                return
            done: queue.Queue = queue.Queue()
            if verb == "arm":
                # Only a JSON `true` confirms: "yes", 1 or [1] are not an operator's confirmation.
                self.requests.put(("arm", body.get("confirmed") is True, done))
            else:
                self.requests.put(("disarm", str(body.get("reason", "operator")), done))
            try:
                error = done.get(timeout=15.0)
            except queue.Empty:
                error = "the executor did not answer within 15 s"
            reply = {"ok": not error, "state": self.ex.state}
            if error:
                reply["error"] = error
            query.reply(query.key_expr, json.dumps(reply))
        return handler

    def _serve_requests(self) -> list:
        """Carries out the queued verbs; their answers go out after the tick that enacts them."""
        answers = []
        while True:
            try:
                verb, arg, done = self.requests.get_nowait()
            except queue.Empty:
                return answers
            error = self.ex.arm_request(arg) if verb == "arm" else (self.ex.disarm(arg) or "")
            if done is not None:
                answers.append((done, error))

    def _publish(self, out) -> None:
        for c in out.commands:
            self.pub_command.put(c.encode())
        for e in out.events:
            self.pub_event.put(e.encode())

    def loop(self) -> None:
        """Ticks on a fixed schedule (monotonic clock, overruns counted), and off schedule
        when a new action arrives or a lost policy wakes it."""
        set_realtime(self.ctx.cfg.executor.realtime_priority)
        period_ns = int(1e9 / self.ctx.cfg.executor.rate_hz)
        next_ns = last_tick = time.monotonic_ns()
        next_status = next_ns
        extra_allowed = True  # one off-schedule tick between two scheduled ones
        while not self.ctx.stopping.is_set():
            if self._wait(next_ns, last_tick if extra_allowed else None):
                extra_allowed = False
            now = time.monotonic_ns()
            if now >= next_ns:
                extra_allowed = True
                late = now - next_ns
                self.lateness_ns.append(late)
                if self.lateness_log is not None:
                    self.lateness_log.append(late)
                next_ns += period_ns
                if now >= next_ns:  # a whole period missed
                    self.ex.counters["overruns"] += 1
                    next_ns = now + period_ns
            last_tick = now
            answers = self._serve_requests()
            if answers:  # a verb may block (arming waits for the node's session): tick after it
                now = time.monotonic_ns()
            self._poll_action()
            self._publish(self.ex.tick(now))
            for done, error in answers:
                done.put(error)
            if now >= next_status:
                self._publish_status(now)
                next_status = now + STATUS_PERIOD_NS

    def _wait(self, next_ns: int, last_tick: int | None) -> bool:
        """Sleeps until the next scheduled tick, a wake (a lost policy), or, unless
        `last_tick` is None, a new action at least MIN_TICK_GAP_NS after it (taken into the
        executor: True)."""
        while True:
            now = time.monotonic_ns()
            if now >= next_ns:
                return False
            if last_tick is not None and now - last_tick >= MIN_TICK_GAP_NS \
                    and self._poll_action():
                return True
            if self.wake.wait(min(next_ns - now, ACTION_POLL_NS) / 1e9):
                self.wake.clear()
                return False

    def _publish_status(self, now: int) -> None:
        late = sorted(self.lateness_ns)
        stats = {"p50": late[len(late) // 2], "p99": late[int(len(late) * 0.99)],
                 "max": late[-1]} if late else {"p50": 0, "p99": 0, "max": 0}
        msg = self.ex.status(now, self.ctx.bus.total_malformed(),
                             {k: v / 1e6 for k, v in stats.items()})
        self.pub_status.put(msg.encode())

    def shutdown(self) -> None:
        self.ex.disarm("executor shutting down")
        self._publish(self.ex.tick(time.monotonic_ns()))
        for q in self._queryables:
            q.undeclare()
        self._liveliness.undeclare()
        self._action_sub.undeclare()


def body(ctx: WorkerContext, make_executor=Executor, on_exit=None) -> None:
    """The worker: connect, wire, loop, shut down. `make_executor` and `on_exit(executor,
    process)` let a benchmark run the same process around an instrumented executor (with
    `on_exit` given, every scheduled tick's lateness is kept in `process.lateness_log`)."""
    cfg = ctx.cfg
    arm = FrankaArm(_arm_settings(cfg))
    if not _connect(arm, ctx):
        return
    ex = make_executor(arm, Safety(cfg.safety, policy_period_s=1.0 / cfg.policy.rate_hz),
                       delta_from=cfg.executor.delta_from)
    proc = None
    try:
        proc = ExecutorProcess(ctx, arm, ex)
        if on_exit is not None:
            proc.lateness_log = []
        proc.wire()
        ctx.ready()
        try:
            proc.loop()
        finally:
            proc.shutdown()
    finally:
        arm.close()
        if on_exit is not None:
            on_exit(ex, proc)


def main(argv: list[str] | None = None) -> int:
    return run_worker("executor", worker_argv(argv), body)


if __name__ == "__main__":
    sys.exit(main())
