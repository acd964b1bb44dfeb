"""The scripted expert: a phase machine over the twin's privileged state, pure numpy.

    approach (above the object) → descend → grasp → lift → carry (above the place) → lower →
    release → retreat → done

`Expert.act(state)` returns the 7-DoF delta action of `agent.bus.messages.Action`: (dx, dy, dz)
m and a base-frame rotation vector, rad, toward the phase's waypoint and capped per step, and
the gripper in [0, 1] (1 open). It is meant to be applied as "goal = measured TCP + delta", one
action per policy period; it is closed-loop, so a lagging arm only slows it down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.bus.messages import TwinState
from safety.rotation import compose_rotvec, quat_from_rotvec, rotvec_between

# The TCP pointing down, x forward (the ready pose's orientation).
DOWN_XYZW = np.array([1.0, 0.0, 0.0, 0.0])
PHASES = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat", "done")


@dataclass(frozen=True)
class ExpertParams:
    max_step_m: float = 0.03  # per action (the executor caps at 0.05 m)
    max_step_rad: float = 0.12
    hover_m: float = 0.10  # above the object's centre while approaching
    grasp_depth_m: float = 0.0  # the TCP at the object's centre height, plus this
    lift_z_m: float = 0.16
    release_above_m: float = 0.035  # the object's bottom above the place's floor when released
    at_m: float = 0.008  # a waypoint counts as reached within this
    at_rad: float = 0.06
    grasp_steps: int = 4  # policy steps to close the hand
    release_steps: int = 3
    missed_width_m: float = 0.01  # the hand closed on nothing: try again


def yaw_of(quaternion_xyzw) -> float:
    x, y, z, w = quaternion_xyzw
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def grasp_yaw(object_yaw: float) -> float:
    """The cube's yaw folded into [-pi/4, pi/4]: its faces are every quarter turn."""
    return (object_yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def down_with_yaw(yaw: float) -> np.ndarray:
    return compose_rotvec(DOWN_XYZW, [0.0, 0.0, yaw])


def step_toward(position, quaternion, goal_position, goal_quaternion, p: ExpertParams):
    """(dx, dy, dz, rx, ry, rz): toward the goal, translation and rotation capped."""
    d = np.asarray(goal_position, float) - np.asarray(position, float)
    n = float(np.linalg.norm(d))
    if n > p.max_step_m:
        d *= p.max_step_m / n
    r = rotvec_between(quaternion, goal_quaternion)
    a = float(np.linalg.norm(r))
    if a > p.max_step_rad:
        r *= p.max_step_rad / a
    return np.r_[d, r]


class Expert:
    """One episode's phase machine; `reset()` between episodes."""

    def __init__(self, params: ExpertParams = ExpertParams()):
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.phase, self._count, self._yaw, self.attempts = "approach", 0, None, 0

    def act(self, state: TwinState) -> np.ndarray:
        p, info = self.params, state.info
        ee = np.asarray(state.ee_pose, float)
        obj = np.asarray(state.objects[info["object"]], float)
        place = np.asarray(state.objects[info["place"]], float)
        if self._yaw is None or self.phase == "approach":
            self._yaw = grasp_yaw(yaw_of(obj[3:]) - yaw_of(DOWN_XYZW))
        goal, gripper = self._waypoint(ee, obj, place, state, info)
        q_goal = down_with_yaw(self._yaw)
        if self.phase == "done":
            return np.r_[np.zeros(6), 1.0]
        return np.r_[step_toward(ee[:3], ee[3:], goal, q_goal, p), gripper]

    def _reached(self, ee, goal) -> bool:
        near = np.linalg.norm(ee[:3] - goal) < self.params.at_m
        turned = np.linalg.norm(rotvec_between(ee[3:], down_with_yaw(self._yaw))) < self.params.at_rad
        return bool(near and turned)

    def _advance(self, to: str) -> None:
        self.phase, self._count = to, 0

    def _waypoint(self, ee, obj, place, state, info):
        p, half = self.params, info.get("cube_half_m", 0.02)
        above_obj = obj[:3] + [0.0, 0.0, p.hover_m]
        at_obj = np.r_[obj[:2], obj[2] + p.grasp_depth_m]
        above_place = np.r_[place[:2], p.lift_z_m]
        release = np.r_[place[:2], place[2] + 0.005 + half + p.release_above_m]
        phase = self.phase
        if phase == "approach":
            if self._reached(ee, above_obj):
                self._advance("descend")
            return above_obj, 1.0
        if phase == "descend":
            if self._reached(ee, at_obj):
                self._advance("grasp")
            return at_obj, 1.0
        if phase == "grasp":
            self._count += 1
            if self._count > p.grasp_steps:
                self._advance("lift")
            return at_obj, 0.0
        if phase == "lift":
            lifted = np.r_[ee[:2], p.lift_z_m]
            if state.gripper_width_m < p.missed_width_m:
                self.attempts += 1
                self._advance("approach")
                return above_obj, 1.0
            if ee[2] > p.lift_z_m - 0.03:
                self._advance("carry")
            return np.r_[obj[:2], p.lift_z_m] if ee[2] < obj[2] + 0.05 else lifted, 0.0
        if phase == "carry":
            if state.gripper_width_m < p.missed_width_m:
                self.attempts += 1
                self._advance("approach")
                return above_obj, 1.0
            if self._reached(ee, above_place):
                self._advance("lower")
            return above_place, 0.0
        if phase == "lower":
            if self._reached(ee, release):
                self._advance("release")
            return release, 0.0
        if phase == "release":
            self._count += 1
            if self._count > p.release_steps:
                self._advance("retreat")
            return release, 1.0
        retreat = np.r_[place[:2], p.lift_z_m + 0.04]
        if phase == "retreat" and self._reached(ee, retreat):
            self._advance("done")
        return retreat, 1.0


def act(expert: Expert, state: TwinState) -> np.ndarray:
    """`expert.act(state)`: the (7,) action for this state."""
    return expert.act(state)


__all__ = ["Expert", "ExpertParams", "PHASES", "act", "quat_from_rotvec"]
