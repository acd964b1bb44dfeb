"""`FrankaArm`: the executor's arm, over franka-node's protocol with `franka_node` (the PyPI
client). The same class drives the real node and the MuJoCo twin.

Lifecycle: `connect()` opens the client and waits for the first state; `engage()` takes the
lease and enables a Cartesian targets session; `set_goal(pose7)` hands the client a goal, which
its streamer paces under the node's `max_step` and `max_lead`; `brake()` stops the session and
keeps the lease, `disengage()` stops it and releases the lease; `close()` ends everything (and
waits for them). Never rely on `__del__`.

The node's `stop` blocks for the library's settle (about 0.3 s, at most 5 s) while its state
pauses, so `brake()` and `disengage()` return at once and run the verbs on a thread of their
own, in the order called; `stopping` is true until they are over (and, after a brake, a state
newer than the stop has arrived). The executor's loop keeps ticking meanwhile; `engage()`
refuses (`ArmBusyError`) until the stop is over.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("ecot.executor.arm")


class ArmNotConnectedError(RuntimeError):
    """The node gave no state: not reachable, or not serving this arm."""


class ArmBusyError(RuntimeError):
    """The node is still stopping the last session: no new one until it has."""


# A brake waits this long for a state newer than its stop (the node resumes publishing).
FRESH_STATE_AFTER_STOP_S = 0.5
# `close()` waits this long for the stop verbs: the library's longest settle (5 s) and a second.
CLOSE_TIMEOUT_S = 6.0


@dataclass(frozen=True)
class ArmReading:
    """The newest arm state, reduced to what the executor uses."""
    position_m: np.ndarray     # (3,) TCP, base frame
    quat_xyzw: np.ndarray      # (4,)
    speed_mps: float           # TCP speed from successive states
    velocity_mps: np.ndarray   # (3,) TCP velocity from successive states
    phase: str
    robot_mode: str
    has_errors: bool
    success_rate: float
    holder: int
    t_node_ns: int
    received_ns: int
    gripper_width_m: float


@dataclass(frozen=True)
class ArmSettings:
    endpoint: str
    name: str
    rate_hz: float
    max_velocity_mps: float
    max_angular_velocity_radps: float
    lead_m: float
    angular_lead_rad: float
    open_width_m: float
    grasp_force_n: float
    connect_timeout_s: float


class FrankaArm:
    def __init__(self, settings: ArmSettings):
        self.settings = settings
        self._node = None
        self._arm = None
        self._targets = None
        self._lock = threading.Lock()
        self._prev = None  # (t_node_ns, position) of the previous state
        self._velocity_mps = np.zeros(3)
        self._gripper_open: bool | None = None
        self._verbs: threading.Thread | None = None  # the newest stop verb's thread

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self) -> None:
        import franka_node  # the client; light (zenoh + numpy)
        s = self.settings
        self._node = franka_node.Node(s.endpoint)
        self._arm = self._node.arm(s.name)
        self._arm.on_state(self._on_state)
        try:
            self._arm.state(timeout=s.connect_timeout_s)
        except franka_node.NodeTimeout:
            self.close()
            raise ArmNotConnectedError(
                f"no state from arm {s.name!r} at {s.endpoint} within {s.connect_timeout_s} s "
                "(is franka-node, or the twin, running?)") from None

    @property
    def engaged(self) -> bool:
        t = self._targets
        return t is not None and not t._done()

    @property
    def stopping(self) -> bool:
        """A `brake()` or `disengage()` is still running (the node settles, its state paused)."""
        t = self._verbs
        return t is not None and t.is_alive()

    def engage(self) -> None:
        """Takes the lease and starts a Cartesian session; raises `franka_node.NodeError`, or
        `ArmBusyError` while a stop is running."""
        s = self.settings
        if self.stopping:
            raise ArmBusyError("the node is still stopping the last session")
        if self.engaged:
            return
        self._arm.acquire()
        self._targets = self._arm.cartesian_targets(
            max_velocity=s.max_velocity_mps, max_angular_velocity=s.max_angular_velocity_radps,
            lead=s.lead_m, angular_lead=s.angular_lead_rad, rate=s.rate_hz)
        self._gripper_open = None

    def brake(self) -> None:
        """Stops the session now and keeps the lease: the node decelerates in place from its own
        trajectory state (the library's stop), the fastest exact stop there is. Returns at once;
        `stopping` until the node has settled and sent a state again. `engage()` starts a new
        session after that."""
        targets, self._targets = self._targets, None
        if targets is not None:
            self._in_background("brake", lambda: self._stop_and_wait_state(targets))

    def disengage(self) -> None:
        """Stops the session and gives the lease back; safe to call in any state. Returns at
        once (`stopping` until it is done)."""
        targets, self._targets = self._targets, None
        self._in_background("disengage", lambda: self._end(targets))

    def wait_stopped(self, timeout_s: float) -> bool:
        """Waits for the stop verbs to finish; whether they did in time."""
        t = self._verbs
        if t is not None:
            t.join(timeout_s)
        return not self.stopping

    def _in_background(self, what: str, verb) -> None:
        """Runs `verb` on a thread of its own after the verbs called before it."""
        before = self._verbs

        def run():
            if before is not None:
                before.join()
            try:
                verb()
            except Exception as e:  # noqa: BLE001 - the node may have ended the session already
                log.warning("%s: %s", what, e)

        t = threading.Thread(target=run, name=f"arm-{what}", daemon=True)
        self._verbs = t
        t.start()

    def _stop_and_wait_state(self, targets) -> None:
        stopped_ns = time.monotonic_ns()
        targets.stop()  # blocks for the node's settle
        # The node paused its state while it settled: wait for a fresh one, so the safety layer
        # judges the arm by its state after the stop, not by the last one before it.
        deadline = time.monotonic() + FRESH_STATE_AFTER_STOP_S
        while time.monotonic() < deadline:
            r = self.reading()
            if r is not None and r.received_ns > stopped_ns:
                return
            time.sleep(0.002)

    def _end(self, targets) -> None:
        errors = []
        if targets is not None:
            try:
                targets.stop()
            except Exception as e:  # the node may have ended the session already
                errors.append(e)
        try:
            if self._arm is not None and self._arm._token is not None:
                self._arm.release()
        except Exception as e:
            errors.append(e)
        for e in errors:
            log.warning("disengage: %s", e)

    def close(self) -> None:
        self.disengage()
        if not self.wait_stopped(CLOSE_TIMEOUT_S):
            log.warning("close: the node's stop did not return within %s s", CLOSE_TIMEOUT_S)
        node, self._node = self._node, None
        if node is not None:
            node.close()

    # -- state -------------------------------------------------------------------------------

    def _on_state(self, state) -> None:
        pos = np.asarray(state.position, dtype=float)
        with self._lock:
            if self._prev is not None:
                dt = (state.t_node_ns - self._prev[0]) * 1e-9
                if dt > 0:
                    self._velocity_mps = (pos - self._prev[1]) / dt
            self._prev = (state.t_node_ns, pos)

    def reading(self) -> ArmReading | None:
        arm = self._arm
        state = arm._latest if arm is not None else None
        if state is None:
            return None
        g = arm.gripper._latest
        with self._lock:
            velocity = self._velocity_mps.copy()
        return ArmReading(
            position_m=np.array(state.position), quat_xyzw=np.array(state.quaternion),
            speed_mps=float(np.linalg.norm(velocity)), velocity_mps=velocity, phase=state.phase, robot_mode=state.robot_mode,
            has_errors=state.has_errors, success_rate=state.control_command_success_rate,
            holder=state.holder, t_node_ns=state.t_node_ns, received_ns=state.received_ns,
            gripper_width_m=float(g.width) if g is not None else float("nan"))

    # -- commands ----------------------------------------------------------------------------

    def set_goal(self, position_m, quat_xyzw) -> None:
        self._targets.move_to(np.r_[np.asarray(position_m, float), np.asarray(quat_xyzw, float)])

    def set_gripper(self, open_: bool) -> None:
        """Fire and forget; only when the command changes."""
        if self._gripper_open == open_:
            return
        s = self.settings
        if open_:
            self._arm.gripper.move(s.open_width_m, wait=False)
        else:
            self._arm.gripper.grasp(0.0, s.grasp_force_n, wait=False)
        self._gripper_open = open_

    def wait_still(self, speed_mps: float, timeout_s: float) -> bool:
        """Waits until the TCP is slower than `speed_mps`; whether it got there in time."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r = self.reading()
            if r is not None and r.speed_mps < speed_mps:
                return True
            time.sleep(0.02)
        return False
