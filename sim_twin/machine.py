"""One arm's state machine, as franka-node runs it, over the twin instead of a robot.

    Idle ─acquire─▶ Acquired ─enable─▶ Active ─stop | watchdog | lease lost─▶ Stopping ─▶ Idle
                       │ home ▶ Homing ─arrived | stop | timeout─▶ Stopping ─▶ Acquired

Events come from the transport (`node.py`) through `ArmMachine.post`; the arm thread drains
them: commands and lease events in arrival order, then the newest target of the drain (older
ones count as `dropped`). No Zenoh here: publishing goes through the callables it is given.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import wire
from .guard import Guard, GuardOptions, from_the_commander
from .sim import READY_Q_RAD, TwinSim
from .verbs import Counts, Verbs
from .wire import ACQUIRED, ACTIVE, FAULTED, HOMING, IDLE, STOPPING  # noqa: F401 (re-exported)

log = logging.getLogger("sim_twin.node")

HOME_TOLERANCE_RAD, HOME_SETTLE_TICKS, HOME_TIMEOUT_S = 0.02, 10, 60.0
REST_JOINT_VELOCITY_RADPS = 0.01
GRIPPER_STATE_HZ = 20
MAX_TARGETS_IN_FLIGHT = 64


@dataclass(frozen=True)
class ArmParams:
    """The `[[arm]]` settings the twin mirrors (franka-node's defaults)."""
    name: str = "panda"
    state_hz: int = 100
    hold_after_ms: int = 200
    stop_after_ms: int = 2000
    joint_budget_fraction: float = 0.2
    guard: GuardOptions = field(default_factory=GuardOptions)


class ArmMachine(Verbs):
    def __init__(self, params: ArmParams, sim: TwinSim):
        self.params, self.sim = params, sim
        self.attach(lambda b: None, lambda b: None, lambda s: None)
        # Whether a client's lease token exists now (the transport asks Zenoh): a loss that
        # overtook a re-declaration of the same key must not drop the new lease.
        self.lease_present: Callable[[int], bool] = lambda client: False
        self._queue: queue.Queue = queue.Queue()
        self._in_flight, self._in_flight_lock = 0, threading.Lock()
        self.phase, self.holder, self.alive = IDLE, 0, set()
        self.guard: Guard | None = None
        self.counts, self.channel_dropped, self.decode_failures = Counts(), 0, 0
        self.holding, self.accepted_seq = False, (0, 0)
        self.last_accept_ns = self.last_target_ns = time.monotonic_ns()
        self._homing: dict | None = None
        self._gripper_seq: dict[int, int] = {}
        self._gripper_homing = False
        self._ticks, self.episode, self._episode_live = 0, None, None
        self.status_snapshot: dict = {}

    # -- the transport's side --------------------------------------------------------------

    def attach(self, publish_state: Callable[[bytes], None], publish_gripper: Callable[[bytes], None],
               publish_episode: Callable[[str], None]) -> None:
        """Where `state`, `gripper/state` and `episode` samples go; before `run`."""
        self._publish_state, self._publish_gripper = publish_state, publish_gripper
        self._publish_episode = publish_episode

    def post(self, *event) -> None:
        if event[0] == "target":
            with self._in_flight_lock:
                if self._in_flight >= MAX_TARGETS_IN_FLIGHT:
                    self.channel_dropped += 1
                    return
                self._in_flight += 1
        self._queue.put(event)

    # -- the arm thread --------------------------------------------------------------------

    def run(self, stopping: threading.Event) -> None:
        period_ns = int(1e9 / self.params.state_hz)
        next_tick = time.monotonic_ns()
        while not stopping.is_set():
            now = time.monotonic_ns()
            try:
                if now >= next_tick:
                    self.tick()
                    next_tick = max(next_tick + period_ns, now)
                    # What came during the tick goes before the next one: ticks that run late
                    # (a loaded host) are back to back, and targets waited behind them for
                    # seconds until the stop watchdog ended the session.
                    wait_s = 0.0
                else:
                    wait_s = (next_tick - now) * 1e-9
                try:
                    event = (self._queue.get(timeout=wait_s) if wait_s > 0
                             else self._queue.get_nowait())
                except queue.Empty:
                    continue
                self._batch(event)
            except Exception:  # a bug must fault the arm, not kill the thread that publishes it
                log.exception("arm %s: the arm thread failed; Faulted", self.params.name)
                self.sim.end_session()
                self.guard, self.phase = None, FAULTED
        self._end_session("shutdown", "shutting down")
        while not self._queue.empty():
            event = self._queue.get_nowait()
            if event[0] == "cmd":
                event[3](wire.reply("shutting down"))

    def _batch(self, first) -> None:
        newest, newest_width, event = None, None, first
        while True:
            kind = event[0]
            if kind == "target":
                with self._in_flight_lock:
                    self._in_flight -= 1
                if newest is not None:
                    self.counts.dropped += 1
                newest = event
            elif kind == "gripper" and event[1].kind == wire.GRIPPER_WIDTH:
                if newest_width is not None:
                    self.counts.dropped += 1
                newest_width = event[1]
            elif kind == "gripper":
                if newest_width is not None:
                    self._gripper_target(newest_width)
                    newest_width = None
                self._gripper_target(event[1])
            else:
                self._handle(event)
            try:
                event = self._queue.get_nowait()
            except queue.Empty:
                break
        if newest_width is not None:
            self._gripper_target(newest_width)
        if newest is not None:
            self._target(newest[1], newest[2])

    def _handle(self, event) -> None:
        kind = event[0]
        if kind == "cmd":
            self._command(*event[1:])
        elif kind == "lease_alive":
            self.alive.add(event[1])
        elif kind == "lease_lost":
            self._lease_lost(event[1])
        elif kind == "reset":
            # ("reset", do_reset() -> reply bytes, reply): in this thread, between targets, so
            # the guard steps from the new pose at once (as if the arm had been moved there).
            body = event[1]()
            if self.guard is not None and self.guard.kind == wire.KIND_CARTESIAN:
                self.guard.reseed(self.sim.reading().pose)
            event[2](body)

    # -- targets ---------------------------------------------------------------------------

    def _target(self, msg: wire.TargetMsg, received_ns: int) -> None:
        if self.phase == HOMING:
            return self._refuse(msg, "homing")
        if self.phase != ACTIVE or self.guard is None:
            return self._refuse(msg, "not active")
        cartesian = self.guard.kind == wire.KIND_CARTESIAN
        measured = self._measured_pose if cartesian else None
        reason = self.guard.check(msg, received_ns, measured)
        if reason is None:
            self.sim.set_target(msg.data)
            self.counts.accepted += 1
            self.accepted_seq = (msg.seq, msg.t_send_ns)
            self.last_accept_ns = self.last_target_ns = time.monotonic_ns()
            if self.holding:
                self.holding = False
                log.info("arm %s: targets resumed", self.params.name)
            return None
        if from_the_commander(reason):
            self.last_target_ns = time.monotonic_ns()
        return self._refuse(msg, reason)

    def _refuse(self, msg, reason: str) -> None:
        self.counts.refused += 1
        log.debug("arm %s: target seq %d from %d refused: %s", self.params.name, msg.seq,
                  msg.client_id, reason)

    def _gripper_target(self, msg: wire.GripperMsg) -> None:
        reason = self._gripper_reason(msg)
        if reason is not None:
            self.counts.refused += 1
            log.debug("arm %s: gripper seq %d from %d refused: %s", self.params.name, msg.seq,
                      msg.client_id, reason)
            return
        self._gripper_seq[msg.client_id] = msg.seq
        if msg.kind == wire.GRIPPER_WIDTH:
            self.sim.gripper_width(msg.width)
        else:
            self.sim.gripper_grasp(msg.width, msg.force)

    def _gripper_reason(self, msg: wire.GripperMsg) -> str | None:
        if msg.kind not in (wire.GRIPPER_WIDTH, wire.GRIPPER_GRASP):
            return f"unsupported gripper kind {msg.kind}"
        if msg.client_id == 0 or msg.client_id != self.holder:
            return f"client {msg.client_id} is not the holder"
        last = self._gripper_seq.get(msg.client_id, 0)
        if msg.seq <= last:
            return f"seq {msg.seq} not after {last}"
        max_width = self.sim.gripper.state().max_width_m
        if not (np.isfinite(msg.width) and 0.0 <= msg.width <= max_width):
            return f"width {msg.width} outside 0..={max_width}"
        if msg.kind == wire.GRIPPER_GRASP and not (np.isfinite(msg.force) and msg.force >= 0):
            return f"force {msg.force} must be finite and non-negative"
        return None

    # -- ticks -----------------------------------------------------------------------------

    def tick(self) -> None:
        self._reading = self.sim.reading()
        self._measured_pose = self._reading.pose
        if self.phase == ACTIVE:
            self._watchdog()
        elif self.phase == HOMING:
            self._tick_homing()
        self.publish_state()
        self._ticks += 1
        if self._ticks >= max(1, self.params.state_hz // GRIPPER_STATE_HZ):
            self._ticks = 0
            self._publish_gripper_state()

    def _watchdog(self) -> None:
        now = time.monotonic_ns()
        if now - self.last_target_ns >= self.params.stop_after_ms * 1_000_000:
            self._stop_to("no target within stop_after", IDLE)
        elif not self.holding and now - self.last_accept_ns >= self.params.hold_after_ms * 1e6:
            self.holding = True
            log.info("arm %s: holding (no target accepted within hold_after)", self.params.name)

    def _tick_homing(self) -> None:
        r, homing = self._reading, self._homing
        within = bool(np.all(np.abs(r.q_rad - READY_Q_RAD) <= HOME_TOLERANCE_RAD))
        at_rest = bool(np.all(np.abs(r.dq_radps) < REST_JOINT_VELOCITY_RADPS))
        homing["within"] = homing["within"] + 1 if within else 0
        if within and (at_rest or homing["within"] >= HOME_SETTLE_TICKS):
            self._finish_home("homed", None)
        elif time.monotonic_ns() - homing["started_ns"] >= HOME_TIMEOUT_S * 1e9:
            self._finish_home("home timed out", "home timed out")

    def publish_state(self) -> None:
        r = getattr(self, "_reading", None) or self.sim.reading()
        in_session = self.phase in (ACTIVE, HOMING, STOPPING) and self.guard is not None
        flags = (wire.FLAG_HOLDING if self.holding and self.phase == ACTIVE else 0) | (
            wire.FLAG_JOINTS if in_session and self.guard.kind == wire.KIND_JOINTS else 0)
        moving = self.phase in (ACTIVE, HOMING)
        c = self.counts
        self._publish_state(wire.encode_state(wire.StateFields(
            phase=self.phase, robot_mode=wire.ROBOT_MODE_MOVE if moving else wire.ROBOT_MODE_IDLE,
            has_errors=False, flags=flags, client_id=self.holder,
            seq_accepted=self.accepted_seq[0], t_send_ns_accepted=self.accepted_seq[1],
            t_node_ns=time.monotonic_ns(), robot_time_ms=int(r.time_s * 1000),
            success_rate=1.0 if moving else 0.0, q=r.q_rad, dq=r.dq_radps, tau_ext=r.tau_ext_nm,
            o_t_ee=r.o_t_ee, o_f_ext_k=r.f_ext, target=r.target if in_session else r.pose,
            accepted=c.accepted, refused=c.refused, dropped=c.dropped + self.channel_dropped)))
        self._snapshot_status(r)

    def _publish_gripper_state(self) -> None:
        g = self._reading.gripper
        flags = (wire.GRIPPER_CALIBRATED if g.calibrated else 0) | (
            wire.GRIPPER_GRASPED if g.grasped else 0) | (wire.GRIPPER_MOVING if g.moving else 0)
        self._publish_gripper(wire.encode_gripper_state(
            flags, self.holder, time.monotonic_ns(), g.width_m, g.commanded_m, g.max_width_m))

    def _snapshot_status(self, r) -> None:
        """What the 1 Hz status reads (a dict swapped whole, so a reader never sees a mix)."""
        g, c = r.gripper, self.counts
        mode = None
        if self.guard is not None and self.phase in (ACTIVE, HOMING, STOPPING):
            mode = wire.KIND_NAMES[self.guard.kind]
        self.status_snapshot = {
            "name": self.params.name, "phase": wire.PHASES[self.phase], "holder": self.holder,
            "mode": mode, "accepted": c.accepted, "refused": c.refused,
            "dropped": c.dropped + self.channel_dropped, "decode_failures": self.decode_failures,
            "success_rate": 1.0 if self.phase in (ACTIVE, HOMING) else 0.0, "recording": None,
            "episode": self.episode,
            "gripper": {"width": round(g.width_m, 6), "calibrated": g.calibrated,
                        "grasped": g.grasped, "fault": g.fault}}
