"""The Franka Hand in the twin: two position-servoed fingers, a width ramp at the hand's speed,
and a grasp that presses with the commanded force. Called once per physics step, under the
simulation lock; `state()` is what franka-node publishes on `gripper/state`."""

from __future__ import annotations

from dataclasses import dataclass

MAX_WIDTH_M = 0.08
SPEED_MPS = 0.1  # franka-node's gripper_speed
MOVE_FORCE_N = 35.0  # per finger, for a width move
EPSILON_M = 0.005  # libfranka's grasp epsilons, inner and outer
DEADBAND_M = 0.001  # a width within this of the last commanded one is not resent
STALL_SPEED_MPS = 0.002
STALL_S = 0.05
# A grasp drives the setpoint this far past closed, so the servo saturates at the force.
GRASP_OVERDRIVE_M = 0.06


@dataclass(frozen=True)
class GripperReading:
    width_m: float
    commanded_m: float
    max_width_m: float
    moving: bool
    grasped: bool
    calibrated: bool = True
    fault: bool = False


class GripperModel:
    def __init__(self, width_m: float = MAX_WIDTH_M):
        self.reset(width_m)

    def reset(self, width_m: float) -> None:
        self.setpoint_m = width_m
        self.goal_m = width_m
        self.commanded_m = width_m
        self.force_n = MOVE_FORCE_N
        self.mode = "width"
        self.grasp_width_m = None
        self.moving = False
        self._stalled_s = 0.0
        self.width_m = width_m

    def command_width(self, width_m: float) -> bool:
        """Returns False when within the deadband of the last command (nothing sent)."""
        if self.mode == "width" and abs(width_m - self.commanded_m) <= DEADBAND_M:
            return False
        self.mode, self.goal_m, self.commanded_m = "width", width_m, width_m
        self.force_n, self.grasp_width_m = MOVE_FORCE_N, None
        self._start()
        return True

    def grasp(self, width_m: float, force_n: float) -> None:
        self.mode, self.goal_m, self.commanded_m = "grasp", -GRASP_OVERDRIVE_M, width_m
        self.force_n, self.grasp_width_m = force_n, width_m
        self._start()

    def stop(self) -> None:
        self.mode, self.goal_m, self.setpoint_m = "width", self.width_m, self.width_m
        self.grasp_width_m, self.moving = None, False

    def _start(self) -> None:
        """A new command ramps from where the fingers are (not from an overdriven setpoint)."""
        self.setpoint_m = self.width_m
        self.moving, self._stalled_s = True, 0.0

    def step(self, dt: float, width_m: float, width_speed_mps: float) -> tuple[float, float]:
        """(per-finger position setpoint m, per-finger force limit N) for this step."""
        self.width_m = width_m
        delta = self.goal_m - self.setpoint_m
        self.setpoint_m += min(max(delta, -SPEED_MPS * dt), SPEED_MPS * dt)
        if self.moving:
            ramped = abs(self.goal_m - self.setpoint_m) < 1e-9
            blocked = abs(self.setpoint_m - width_m) > 0.002
            still = abs(width_speed_mps) < STALL_SPEED_MPS
            self._stalled_s = self._stalled_s + dt if still and (blocked or ramped) else 0.0
            if (ramped and abs(width_m - self.goal_m) < 5e-4) or self._stalled_s >= STALL_S:
                self.moving = False
        return self.setpoint_m / 2.0, self.force_n

    def grasped(self) -> bool:
        if self.mode != "grasp" or self.moving or self.grasp_width_m is None:
            return False
        return abs(self.width_m - self.grasp_width_m) <= EPSILON_M

    def state(self) -> GripperReading:
        return GripperReading(self.width_m, self.commanded_m, MAX_WIDTH_M, self.moving,
                              self.grasped())
