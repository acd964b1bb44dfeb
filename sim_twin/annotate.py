"""ECoT reasoning labels from the twin's privileged state, in ECoT's format and tag order
(`agent.reasoner.ecot`: the same tags, order and formatting the runtime parses):

    TASK: the instruction. PLAN: numbered subtasks. VISIBLE OBJECTS: name [x1, y1, x2, y2], ...
    (256x256 pixels, projected from the sim) SUBTASK REASONING / SUBTASK: the expert's phase.
    MOVE REASONING / MOVE: ECoT's move primitives of the action direction. GRIPPER POSITION: the
    TCP's pixel now and at the next four steps, a flat list of 10 ints.

MOVE follows ECoT's `primitive_movements.py` (Bridge): the displacement over a window of 4 states
(here: the sum of the next 3 labelled actions, the displacement they command), its translation's
L1 norm capped at 3 * threshold, each axis thresholded, named forward/backward (x),
left/right (y), up/down (z), tilt, rotate (yaw), close/open gripper, or "stop".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.reasoner import ecot
from agent.reasoner.plan import plan_steps, subtask_reason

from .objects import spec

LABEL_PX = 256
MOVE_WINDOW = 3  # actions: ECoT's window of 4 states
MOVE_THRESHOLD_M = 0.03  # ECoT (Bridge): 0.03 per window
ROTATE_THRESHOLD_RAD = 0.3  # ECoT (Bridge): rotation / 10 against 0.03
GRIPPER_POINTS = 5
RELATION_M = 0.015
_NAMES = [{-1: "backward", 1: "forward"}, {-1: "right", 1: "left"}, {-1: "down", 1: "up"},
          {-1: "tilt down", 1: "tilt up"}, {}, {-1: "rotate clockwise", 1: "rotate counterclockwise"},
          {-1: "close gripper", 1: "open gripper"}]
# The expert's phases -> the index of the stage's plan step.
_PLAN_STEP = {"approach": 0, "descend": 0, "grasp": 1, "lift": 1, "carry": 2, "lower": 3,
              "release": 3, "retreat": 3, "done": 3}
_LIFT_STEP = {"approach": 0, "descend": 0, "grasp": 1, "lift": 2, "done": 2}


@dataclass(frozen=True)
class StepRecord:
    """What one policy step leaves for the labels."""
    tcp_m: np.ndarray  # (3,) TCP position, base frame
    objects: dict  # body -> [x, y, z, qx, qy, qz, qw]
    label: np.ndarray  # (7,) the expert's action
    phase: str
    stage: int


@dataclass(frozen=True)
class Camera:
    """A pinhole looking from `pos` at `look_at` (image up toward +z), `fovy_deg`, W x H px."""
    pos: tuple
    look_at: tuple
    fovy_deg: float
    width: int
    height: int

    def project(self, points) -> np.ndarray:
        """(N, 3) base-frame points -> (N, 2) pixels of the 256x256 label image (float)."""
        forward = np.subtract(self.look_at, self.pos, dtype=float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        v = np.asarray(points, float).reshape(-1, 3) - self.pos
        x, y, z = v @ right, v @ up, np.maximum(v @ forward, 1e-6)
        f = (self.height / 2) / math.tan(math.radians(self.fovy_deg) / 2)
        u, w = self.width / 2 + f * x / z, self.height / 2 - f * y / z
        return np.stack((u * LABEL_PX / self.width, w * LABEL_PX / self.height), axis=1)


def _rotate(q, v):
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return v @ r.T


def box_of(body: str, pose, camera: Camera) -> tuple[int, int, int, int] | None:
    """The body's projected bounding box [x1, y1, x2, y2] in 256x256 pixels, or None if out of
    the image."""
    s = spec(body)
    hx, hy, hz = s.half_extent_m
    corners = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1)
                        for sz in (-1, 1)])
    if s.geom in ("bowl", "plate"):  # the body's frame is at its base
        corners[:, 2] += hz
    pts = camera.project(_rotate(pose[3:], corners) + pose[:3])
    lo, hi = np.floor(pts.min(axis=0)), np.ceil(pts.max(axis=0))
    if hi[0] < 0 or hi[1] < 0 or lo[0] > LABEL_PX - 1 or lo[1] > LABEL_PX - 1:
        return None
    x1, y1 = np.clip(lo, 0, LABEL_PX - 1).astype(int)
    x2, y2 = np.clip(hi, 0, LABEL_PX - 1).astype(int)
    return int(x1), int(y1), int(x2), int(y2)


def describe_move(move_vec) -> str:
    """ECoT's `describe_move`: "move forward left down, rotate clockwise, close gripper"."""
    xyz = [_NAMES[i][move_vec[i]] for i in range(3) if move_vec[i] != 0]
    parts = ["move " + " ".join(xyz)] if xyz else []
    tilt = move_vec[3] if move_vec[3] != 0 else move_vec[4]  # roll and pitch are one "tilt"
    parts += [_NAMES[3][tilt]] if tilt != 0 else []
    parts += [_NAMES[i][move_vec[i]] for i in (5, 6) if move_vec[i] != 0]
    return ", ".join(parts) if parts else "stop"


def move_vector(labels: np.ndarray, t: int, step_hand: bool = False) -> np.ndarray:
    """ECoT's `classify_movement` over the next MOVE_WINDOW labelled actions from step t.
    `step_hand` (the recorder's --step-hand-labels): the hand's word is the change that step t's
    own action makes, not the window's; ECoT's window names a close on the two steps before the
    action closes, so those steps pair "close gripper" with an open hand (docs/training.md,
    session 40) and a policy learns that the action's hand need not follow MOVE's."""
    window = labels[t:t + MOVE_WINDOW]
    diff = np.zeros(7)
    diff[:6] = window[:, :6].sum(axis=0)
    l1 = np.abs(diff[:3]).sum()
    if l1 > 3 * MOVE_THRESHOLD_M:
        diff[:3] *= 3 * MOVE_THRESHOLD_M / l1
    before = labels[t - 1, 6] if t > 0 else 1.0  # the hand starts open
    diff[6] = (window[0, 6] if step_hand else window[-1, 6]) - before
    thresholds = np.r_[[MOVE_THRESHOLD_M] * 3, [ROTATE_THRESHOLD_RAD] * 3, 0.5]
    return (1 * (diff > thresholds) - 1 * (diff < -thresholds)).astype(int)


def _relation(delta) -> str:
    return ecot.relation_phrase([0 if abs(d) <= RELATION_M else 1 if d > 0 else -1
                                 for d in delta[:len(ecot.RELATION_PAIRS)]])


class Labeler:
    """The labels of one episode's steps (one string per step, the ACTION text excluded)."""

    def __init__(self, episode, camera: Camera, target_phrase: str = "",
                 hover_m: float | None = None, step_hand: bool = False):
        """`hover_m` (the expert's ExpertParams.hover_m; the recorder's `--hover-labels`):
        while approaching, MOVE REASONING names "below" only while the TCP is above that height
        over the object (`_approach_delta`); None: the object's own side, as twin-v2's data.
        `step_hand` (the recorder's `--step-hand-labels`): MOVE names the hand as `move_vector`'s
        `step_hand`; False: over ECoT's window, as twin-v2's data."""
        self.episode, self.camera, self.hover_m = episode, camera, hover_m
        self.step_hand = step_hand
        names = episode.names
        first = episode.stages[0].object
        self.noun = {b: names.get(b, spec(b).name()) for b in names}
        self.box_name = dict(self.noun)  # what a detector would call each body
        if target_phrase:
            self.noun[first] = target_phrase
        self.plans = [self._plan_steps(s) for s in episode.stages]
        flat = [step for plan in self.plans for step in plan]
        self.plan_text = " ".join(f"{i}. {step}." for i, step in enumerate(flat, 1))
        self.task_text = _sentence(episode.instruction)

    def _plan_steps(self, stage) -> list[str]:
        return plan_steps(stage.goal, self.noun[stage.object],
                          self.noun.get(stage.place, spec(stage.place).name() if stage.place else ""))

    def label(self, records: list[StepRecord], planned_path: bool = False) -> list[str]:
        """`planned_path`: GRIPPER POSITION's next points are where the expert's labels lead
        from this step's TCP (for relabelled policy rollouts, whose executed path is not the
        expert's), instead of the TCP's recorded positions at the next steps."""
        labels = np.array([r.label for r in records], float)
        pixels = self.camera.project(np.array([r.tcp_m for r in records]))
        out = []
        for t, r in enumerate(records):
            idx = [min(t + k, len(records) - 1) for k in range(GRIPPER_POINTS)]
            if planned_path:
                path = r.tcp_m + np.cumsum([np.zeros(3)] + [labels[i, :3] for i in idx[:-1]], 0)
                px = self.camera.project(path)
            else:
                px = pixels[idx]
            points = [int(round(float(v))) for p in px for v in np.clip(p, 0, LABEL_PX - 1)]
            move = describe_move(move_vector(labels, t, self.step_hand))
            out.append(ecot.format_trace(self._steps(r, move, points)))
        return out

    def _steps(self, r: StepRecord, move: str, points: list[int]) -> list[tuple[str, str]]:
        stage = self.episode.stages[min(r.stage, len(self.episode.stages) - 1)]
        plan = self.plans[min(r.stage, len(self.plans) - 1)]
        k = _LIFT_STEP[r.phase] if stage.goal == "lift" else _PLAN_STEP[r.phase]
        texts = {
            ecot.TASK: self.task_text,
            ecot.PLAN: self.plan_text,
            ecot.VISIBLE: self._visible(r.objects),
            ecot.SUBTASK_REASONING: self._subtask_reason(stage, k, r.stage),
            ecot.SUBTASK: plan[k] + ".",
            ecot.MOVE_REASONING: self._move_reason(stage, r, move),
            ecot.MOVE: move,
            ecot.GRIPPER: "[" + ", ".join(str(v) for v in points) + "]",
        }
        return [(tag, texts[tag]) for tag in ecot.BRIDGE_ORDER if tag != ecot.ACTION]

    def _visible(self, objects) -> str:
        parts = []
        for body in self.episode.on_table:
            box = box_of(body, np.asarray(objects[body], float), self.camera)
            if box is not None:
                parts.append(f"a {self.box_name[body]} [{', '.join(str(v) for v in box)}]")
        return ", ".join(parts)

    def _subtask_reason(self, stage, k: int, stage_index: int) -> str:
        return subtask_reason(stage.goal, self.noun[stage.object], self.noun.get(stage.place, ""),
                              k, stage_index)

    def _move_reason(self, stage, r: StepRecord, move: str) -> str:
        o = self.noun[stage.object]
        p = self.noun.get(stage.place, "")
        obj = np.asarray(r.objects[stage.object][:3], float)
        if r.phase == "approach" and self.hover_m is not None:
            what, delta = f"the {o}", _approach_delta(obj, r.tcp_m, self.hover_m)
        elif r.phase in ("approach", "descend"):
            what, delta = f"the {o}", obj - r.tcp_m
        elif r.phase in ("carry", "lower") and stage.place:
            what, delta = f"the {p}", np.asarray(r.objects[stage.place][:3], float) - obj
        elif r.phase == "grasp":
            return f"The gripper is around the {o}, so it should close to grasp it."
        elif r.phase == "release":
            return f"The {o} is {('in' if stage.goal == 'in' else 'on')} the {p}, so the gripper should open to release it."
        elif r.phase == "lift":
            return f"The {o} is grasped and must come clear of the table, so {_should(move)}."
        elif r.phase == "retreat":
            return f"The {o} has been released and the arm backs away from it, so {_should(move)}."
        else:
            return f"The task is complete, so {_should(move)}."
        return f"{_sentence(what + ' is ' + _relation(delta) + ' the gripper')[:-1]}, so {_should(move)}."


def _approach_delta(obj, tcp_m, hover_m: float) -> np.ndarray:
    """The object's offset from the TCP while approaching, its height against the hover point
    (`hover_m` over the object): "below" while the TCP is above that height, no vertical side at
    it or under it. The object itself is below the TCP the whole approach, yet the expert goes
    down only to the hover point (the straight line reaches it over the object, `--down-first`
    travels at it), so "below" told a policy nothing about when to stop going down: twin-v2's
    hand went down to the table far from the object (docs/training.md, session 30)."""
    delta = np.asarray(obj, float) - np.asarray(tcp_m, float)
    over_hover = delta[2] + hover_m  # the hover point's height minus the TCP's
    delta[2] = over_hover if over_hover < -RELATION_M else 0.0
    return delta


def _should(move: str) -> str:
    """"the arm should move up", "the gripper should close", "the arm should stop"."""
    if move in ("close gripper", "open gripper"):
        return f"the gripper should {move.split()[0]}"
    return f"the arm should {move}"


def _sentence(text: str) -> str:
    text = text.strip().rstrip(".")
    return text[:1].upper() + text[1:] + "."
