"""The executor process: `python -m agent.executor --config FILE`.

Wires the `Executor` to the bus (actions, episodes, e-stop, the policy's liveliness, the
arm/disarm queryables) and to the arm, and runs the fixed-rate loop on one thread: every arm
call happens there, so queries are queued to it and answered when done.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time

import zenoh

from safety import Safety

from ..bus.messages import Action, EpisodeEvent, EStop
from ..worker import WorkerContext, run_worker, worker_argv
from .arm import ArmNotConnectedError, ArmSettings, FrankaArm
from .core import Executor

log = logging.getLogger("ecot.executor")

STATUS_PERIOD_NS = 100_000_000  # 10 Hz


def _arm_settings(cfg) -> ArmSettings:
    e = cfg.executor
    return ArmSettings(
        endpoint=cfg.arm.endpoint, name=cfg.arm.name, rate_hz=e.rate_hz,
        max_velocity_mps=e.max_velocity_mps, max_angular_velocity_radps=e.max_angular_velocity_radps,
        lead_m=e.lead_m, angular_lead_rad=e.angular_lead_rad, open_width_m=e.gripper_open_width_m,
        grasp_force_n=e.gripper_grasp_force_n, connect_timeout_s=cfg.arm.connect_timeout_s)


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
        keys, bus = ctx.keys, ctx.bus
        self.pub_command = bus.publisher(keys.command)
        self.pub_event = bus.publisher(keys.safety_event)
        self.pub_status = bus.publisher(keys.executor_status, drop=True)

    def wire(self) -> None:
        keys, bus, ex = self.ctx.keys, self.ctx.bus, self.ex
        bus.subscribe(keys.action, Action,
                      lambda m, k: ex.offer(m, time.monotonic_ns(), time.time_ns()))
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

    def _on_policy_liveliness(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            log.warning("policy worker's liveliness lost: braking")
            self.ex.policy_lost()
            self.wake.set()  # act now, not at the next tick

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
                self.requests.put(("arm", bool(body.get("confirmed", False)), done))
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
        period_ns = int(1e9 / self.ctx.cfg.executor.rate_hz)
        next_ns = time.monotonic_ns()
        next_status = next_ns
        while not self.ctx.stopping.is_set():
            answers = self._serve_requests()
            now = time.monotonic_ns()
            self._publish(self.ex.tick(now))
            for done, error in answers:
                done.put(error)
            if now >= next_status:
                self.pub_status.put(self.ex.status(now, self.ctx.bus.total_malformed()).encode())
                next_status = now + STATUS_PERIOD_NS
            next_ns += period_ns
            late = time.monotonic_ns() - next_ns
            if late > 0:
                self.ex.counters["overruns"] += 1
                next_ns = time.monotonic_ns()
            else:
                self.wake.wait(-late / 1e9)
                self.wake.clear()

    def shutdown(self) -> None:
        self.ex.disarm("executor shutting down")
        self._publish(self.ex.tick(time.monotonic_ns()))
        for q in self._queryables:
            q.undeclare()
        self._liveliness.undeclare()


def body(ctx: WorkerContext) -> None:
    cfg = ctx.cfg
    arm = FrankaArm(_arm_settings(cfg))
    if not _connect(arm, ctx):
        return
    try:
        ex = Executor(arm, Safety(cfg.safety, policy_period_s=1.0 / cfg.policy.rate_hz))
        proc = ExecutorProcess(ctx, arm, ex)
        proc.wire()
        ctx.ready()
        try:
            proc.loop()
        finally:
            proc.shutdown()
    finally:
        arm.close()


def main(argv: list[str] | None = None) -> int:
    return run_worker("executor", worker_argv(argv), body)


if __name__ == "__main__":
    sys.exit(main())
