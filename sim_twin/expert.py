"""The scripted expert: a phase machine over the twin's privileged state, pure numpy.

    per stage: approach (above the object) → descend → grasp → lift → carry (above the place) →
    lower → release → retreat; then the next stage, or done (a `lift` stage ends holding it)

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
from agent.reasoner.orientation import READY_XYZW, hold_step
from safety.rotation import compose_rotvec, quat_from_rotvec, rotvec_between

# The TCP pointing down, x forward (the ready pose's orientation, which the agent's held
# rotation returns to).
DOWN_XYZW = np.array(READY_XYZW)
# Expert.sync: an arm over the object within this (horizontally), below the hover point, goes
# straight down rather than back up to the hover point.
SYNC_DESCEND_XY_M = 0.012
# ... and an arm well under the hover point (by SYNC_LOW_M or more) goes on down from within
# SYNC_LOW_XY_M of the object, on the descent's line to it, as the expert recovers from a push
# in its own descent (`rollout.WideDescentParams`). With 1.2 cm alone, a policy's hand low down
# 2-5 cm off was labelled "back up" while the demonstrations' pushed descents in the same place
# say "down to it": the relation head cannot learn which history it is in (docs/training.md,
# session 34).
SYNC_LOW_M = 0.03
SYNC_LOW_XY_M = 0.05
# Expert.sync: a retreat from a placed object is over once the arm is this far (horizontally)
# from the retreat point; the next stage starts. The expert's own retreat goes straight up; a
# policy's goes on to the next object at its own height, and a retreat that waited for the
# retreat point labelled every later step "released, backing away" (docs/training.md,
# session 36).
SYNC_RETREAT_LEFT_M = 0.05
PHASES = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat", "done")


MAX_GRASP_XY_M = 0.03  # ExpertParams.grasp_xy_m's most: 5 of 16 grasps held 3 cm off


def check_grasp_xy(grasp_xy_m: float) -> None:
    """ValueError naming the recorder's option unless `grasp_xy_m` is 0..MAX_GRASP_XY_M."""
    if not 0.0 <= grasp_xy_m <= MAX_GRASP_XY_M:
        raise ValueError(f"--grasp-xy-m {grasp_xy_m}: within 0..{MAX_GRASP_XY_M} m (the "
                         "fingers hold an object 2 cm off its centre on most grasps, 3 cm off "
                         "on a third; 0: the 8 mm waypoint check alone)")


@dataclass(frozen=True)
class ExpertParams:
    max_step_m: float = 0.03  # per action (the executor caps at 0.05 m)
    max_step_rad: float = 0.12
    hover_m: float = 0.10  # above the object's centre while approaching
    grasp_depth_m: float = 0.0  # the TCP at the object's centre height, plus this
    lift_z_m: float = 0.16
    release_above_m: float = 0.035  # the object's bottom above the place's floor when released
    plate_above_m: float = 0.012  # ... above the plate's top
    stack_above_m: float = 0.008  # ... above the lower object's top
    at_m: float = 0.008  # a waypoint counts as reached within this
    # The descent's end: the hand is at the object also within this horizontally (and at_m
    # vertically), and closes. The fingers hold every object 1.5 cm off its centre (and 15 of
    # 16 at 2 cm, 11 of 16 at 2.5 cm), but at_m asks for 8 mm, less than the 2 px (~1.2 cm)
    # that the policy's layout heads place an object to: a policy low down 1-2 cm off is
    # labelled "move left", sees "at the gripper", stops and never closes (docs/training.md,
    # session 44). 0: at_m alone.
    grasp_xy_m: float = 0.0
    at_rad: float = 0.06
    grasp_steps: int = 4  # policy steps to close the hand
    release_steps: int = 3
    missed_width_m: float = 0.01  # the hand closed on nothing: try again
    # Turn the hand to the object's grasp yaw while approaching (False: keep the ready pose's
    # yaw throughout). The twin's grasps do not need the turn (the fingers square a cube up as
    # they close: 48 of 48 solved either way, docs/training.md), and a policy that cannot see
    # a 10 px cube's yaw cannot learn it: demonstrations without it are easier to imitate.
    turn: bool = True
    # Approach down first: reach the hover height straight down, then go over the object at
    # it (False: the straight line to the hover point). The straight line reaches the hover
    # height only over the object, so a policy learns "at the hover height means over it" and
    # in closed loop dives there ~25 cm off (docs/training.md, session 19); down-first
    # demonstrations cross that height far off, their labels going sideways.
    down_first: bool = False


def yaw_of(quaternion_xyzw) -> float:
    x, y, z, w = quaternion_xyzw
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def grasp_yaw(object_yaw: float, period_rad: float = math.pi / 2) -> float:
    """The object's yaw folded into [-period/2, period/2] (a cube's faces come every quarter
    turn, a bar's every half turn); a round object (period 0) is grasped at yaw 0."""
    if period_rad <= 0:
        return 0.0
    return (object_yaw + period_rad / 2) % period_rad - period_rad / 2


def down_with_yaw(yaw: float) -> np.ndarray:
    return compose_rotvec(DOWN_XYZW, [0.0, 0.0, yaw])


def step_toward(position, quaternion, goal_position, goal_quaternion, p: ExpertParams):
    """(dx, dy, dz, rx, ry, rz): toward the goal, translation and rotation capped."""
    d = np.asarray(goal_position, float) - np.asarray(position, float)
    n = float(np.linalg.norm(d))
    if n > p.max_step_m:
        d *= p.max_step_m / n
    return np.r_[d, hold_step(quaternion, goal_quaternion, p.max_step_rad)]


class Expert:
    """One episode's phase machine over the task's stages; `reset()` between episodes.

    `phase` and `stage` say where it is (the labels' SUBTASK comes from them); `attempts`
    counts re-grasps after a missed grasp or a dropped object."""

    def __init__(self, params: ExpertParams = ExpertParams()):
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.phase, self.stage, self._count, self._yaw, self.attempts = "approach", 0, 0, None, 0
        self._opened_at = np.zeros(3)

    def sync(self, state: TwinState) -> None:
        """Reads the stage and the phase from the state where the phase machine has lost them:
        the arm was driven by someone else (a policy being relabelled, DAgger), so it may hold
        the object without having passed the hover point, have placed it without the lowering,
        or have dropped it. A no-op on the expert's own path (the machine already agrees) and
        on states without `held`/`stages_done` in their info (`services.twin_state` adds them).
        """
        info = state.info
        done, held = info.get("stages_done"), info.get("held")
        if done is None or held is None:
            return
        stages = stages_of(info)
        first_open = next((i for i, d in enumerate(done) if not d), len(stages))
        ee = np.asarray(state.ee_pose, float)
        if first_open != self.stage and not (first_open == self.stage + 1
                                             and self.phase in ("release", "retreat")):
            if first_open >= len(stages):
                self.stage = len(stages) - 1
                self._advance("done")
                return
            if first_open > self.stage:  # placed without the machine: leave upwards
                body = stages[self.stage][0]
                self._opened_at = ee[:3] - np.asarray(state.objects[body][:3], float)
                self._advance("retreat")
                return
            self.stage = first_open  # an earlier stage undone: start it again
            self._advance("approach")
        if (self.phase == "retreat" and first_open == self.stage + 1 < len(stages)
                and self._left_retreat(ee, state, stages[self.stage][2])):
            self.stage = first_open  # placed, and the arm has moved on: the next stage
            self._advance("approach")
        if self.phase in ("release", "retreat", "done"):
            return
        body, goal_kind, _ = stages[self.stage]
        obj = np.asarray(state.objects[body], float)
        if held.get(body, False):
            if self.phase in ("approach", "descend"):  # a lift stage ends in `lift`
                low = ee[2] < self.params.lift_z_m - 0.03
                self._advance("lift" if low or goal_kind == "lift" else "carry")
            return
        if self.phase in ("lift", "carry", "lower"):  # dropped, or never held
            self.attempts += 1
            self._advance("approach")
        if self.phase == "approach" and _descends_from(ee[:3] - obj[:3], self.params.hover_m):
            self._advance("descend")  # already over it, below the hover point: go down

    def act(self, state: TwinState) -> np.ndarray:
        p, info = self.params, state.info
        stages = stages_of(info)
        ee = np.asarray(state.ee_pose, float)
        body, goal_kind, place_body = stages[min(self.stage, len(stages) - 1)]
        obj = np.asarray(state.objects[body], float)
        place = np.asarray(state.objects[place_body], float) if place_body else None
        if not p.turn:
            self._yaw = 0.0
        elif self._yaw is None or self.phase == "approach":
            period = info.get("grasp_period_rad", {}).get(body, math.pi / 2)
            self._yaw = grasp_yaw(yaw_of(obj[3:]) - yaw_of(DOWN_XYZW), period)
        if self.phase == "done":
            return np.r_[np.zeros(6), 0.0 if goal_kind == "lift" else 1.0]
        target = _Target(body, obj, goal_kind, place_body, place, info)
        goal, gripper = self._waypoint(ee, target, state, len(stages))
        return np.r_[step_toward(ee[:3], ee[3:], goal, down_with_yaw(self._yaw), p), gripper]

    def _reached(self, ee, goal) -> bool:
        return bool(np.linalg.norm(ee[:3] - goal) < self.params.at_m and self._turned(ee))

    def _turned(self, ee) -> bool:
        return bool(np.linalg.norm(rotvec_between(ee[3:], down_with_yaw(self._yaw)))
                    < self.params.at_rad)

    def _at_grasp(self, ee, at_obj) -> bool:
        """Whether the hand is within `grasp_xy_m` of the object horizontally and at_m
        vertically, turned: close enough to close on it."""
        p = self.params
        return bool(p.grasp_xy_m > 0 and np.linalg.norm(ee[:2] - at_obj[:2]) < p.grasp_xy_m
                    and abs(ee[2] - at_obj[2]) < p.at_m and self._turned(ee))

    def _left_retreat(self, ee, state: TwinState, place_body: str) -> bool:
        """Whether the arm is SYNC_RETREAT_LEFT_M or more from the retreat point (over where
        the hand opened, `_waypoint`), horizontally."""
        place = state.objects.get(place_body) if place_body else None
        if place is None:
            return False
        return float(np.linalg.norm(ee[:2] - self._retreat_xy(place))) >= SYNC_RETREAT_LEFT_M

    def _retreat_xy(self, place) -> np.ndarray:
        """Where the retreat climbs: over the point where the hand opened above `place`."""
        return np.asarray(place[:2], float) + self._opened_at[:2]

    def _advance(self, to: str) -> None:
        self.phase, self._count = to, 0

    def _missed(self, state, t) -> bool:
        """The hand closed on nothing, or the object fell out: go back for it."""
        if state.gripper_width_m >= self.params.missed_width_m:
            return False
        self.attempts += 1
        self._advance("approach")
        return True

    def _waypoint(self, ee, t: "_Target", state, n_stages: int):
        p, obj, hh = self.params, t.obj, t.half_height_m
        above_obj = obj[:3] + [0.0, 0.0, p.hover_m]
        at_obj = np.r_[obj[:2], obj[2] + p.grasp_depth_m]
        phase = self.phase
        if phase == "approach":
            if self._reached(ee, above_obj):
                self._advance("descend")
            elif (p.down_first and ee[2] > above_obj[2] + p.at_m
                  and np.linalg.norm(ee[:2] - above_obj[:2]) > p.at_m):
                return np.r_[ee[:2], above_obj[2]], 1.0
            return above_obj, 1.0
        # A phase reached on this step acts as the next phase at once (the hand closes on the
        # step it reaches the object, opens on the step it reaches the release point): a step
        # at the object labelled "still open" would be a state a policy without memory never
        # leaves (`agent.training.data.gripper_by_phase` mends the recordings made before).
        if phase == "descend":
            if not (self._reached(ee, at_obj) or self._at_grasp(ee, at_obj)):
                return at_obj, 1.0
            self._advance("grasp")
            phase = "grasp"
        if phase == "grasp":
            self._count += 1
            if self._count > p.grasp_steps:
                self._advance("lift")
            return at_obj, 0.0
        if phase == "lift":
            if self._missed(state, t):
                return above_obj, 1.0
            if ee[2] > p.lift_z_m - 0.03:
                if t.goal == "lift":
                    self._advance("done")
                    return np.r_[ee[:2], p.lift_z_m], 0.0
                self._advance("carry")
            return (np.r_[obj[:2], p.lift_z_m] if ee[2] < obj[2] + 0.05
                    else np.r_[ee[:2], p.lift_z_m]), 0.0
        # The object may sit off-centre in the hand: aim the object, not the TCP.
        offset = ee[:3] - obj[:3]
        above_place = np.r_[t.place[:2] + offset[:2], p.lift_z_m]
        release = np.r_[t.place[:2], t.release_z_m(p)] + offset
        if phase == "carry":
            if self._missed(state, t):
                return above_obj, 1.0
            if self._reached(ee, above_place):
                self._advance("lower")
            return above_place, 0.0
        if phase == "lower":
            if not self._reached(ee, release):
                return release, 0.0
            self._advance("release")
            self._opened_at = offset  # the retreat leaves from where the hand opened
            phase = "release"
        hold = np.r_[t.place[:2], t.release_z_m(p)] + self._opened_at
        if phase == "release":
            self._count += 1
            if self._count > p.release_steps:
                self._advance("retreat")
            return hold, 1.0
        retreat = np.r_[self._retreat_xy(t.place), p.lift_z_m + 0.04]
        if self._reached(ee, retreat):
            self.stage += 1
            self._advance("approach" if self.stage < n_stages else "done")
        return retreat, 1.0


@dataclass(frozen=True)
class _Target:
    """This stage's object and place, as the waypoints need them."""
    body: str
    obj: np.ndarray
    goal: str
    place_body: str
    place: np.ndarray | None
    info: dict

    @property
    def half_height_m(self) -> float:
        return self.info.get("half_height_m", {}).get(self.body, self.info.get("cube_half_m", 0.02))

    def release_z_m(self, p: ExpertParams) -> float:
        """The object's centre height when the hand opens above the place."""
        hh, base = self.half_height_m, float(self.place[2])
        if self.goal == "on":
            return base + 2 * self.info.get("plate_half_height_m", 0.005) + hh + p.plate_above_m
        if self.goal == "stack":
            under = self.info.get("half_height_m", {}).get(self.place_body, 0.02)
            return base + under + hh + p.stack_above_m
        return base + 0.005 + hh + p.release_above_m


def _descends_from(offset_m, hover_m: float) -> bool:
    """Whether an arm at this offset from the object (TCP minus object centre, m), found in the
    approach, is already over it (see SYNC_LOW_M)."""
    below_m = hover_m - float(offset_m[2])
    if below_m <= 0:
        return False
    reach_m = SYNC_LOW_XY_M if below_m >= SYNC_LOW_M else SYNC_DESCEND_XY_M
    return float(np.linalg.norm(offset_m[:2])) < reach_m


def stages_of(info: dict) -> list[tuple[str, str, str]]:
    """The task's stages (object, goal, place) from the twin state's info; legacy states carry
    only `object` and `place`."""
    if info.get("stages"):
        return [tuple(s) for s in info["stages"]]
    return [(info["object"], "in", info["place"])]


def act(expert: Expert, state: TwinState) -> np.ndarray:
    """`expert.act(state)`: the (7,) action for this state."""
    return expert.act(state)


__all__ = ["Expert", "ExpertParams", "PHASES", "act", "quat_from_rotvec"]
