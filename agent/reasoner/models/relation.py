"""The relation head: MOVE REASONING's side of the target from the gripper, read off the numbers
the layout heads write, instead of by the decoder.

With the layout heads the trace's target box and the gripper's point are right to ~2 px on new
layouts, yet the decoder, given them, names the label's sideways side on ~0.6 of held-out steps
and in closed loop mostly names none (docs/training.md, session 25), while a small MLP on the
same numbers and the TCP's position names it on ~0.95 (session 26). A checkpoint that ships
`relation.safetensors` (written by `python -m agent.training.relation`) has the reasoner open
MOVE REASONING with the relation: for a SUBTASK that moves to an object ("Move to the red
cube.") or carries one to a place ("Move the red cube to the bowl."), the step starts
"The red cube is in front of and to the left of the gripper," and the decoder writes the rest
(", so the arm should move ..."), as the layout heads open GRIPPER POSITION. Other subtasks
(grasp, lift, release) and frames where the heads did not find the target, or the arm's state
is missing, leave the step to the decoder.

The features (`features`) are the target's box (centre and size) and the gripper's point in the
256 px label frame, their difference, the TCP's position (m, the policy's proprio) and whether
the subtask carries (the place's side of the held object, sim_twin/annotate.py). The labels'
relation is a 3-D rule (1.5 cm a side), so the TCP's height is what tells "below" from "at".

A twin-spatial SUBTASK names its object by a phrase ("Move to the red cube on the left."),
and VISIBLE OBJECTS lists two red cubes. The fit also stores the camera's affine fit from the
TCP's position to GRIPPER POSITION's first point (`fit_image_axes`), through which
`pick_box` reads which box lies to the robot's left, farther from it, or next to the plate.
"""

from __future__ import annotations

import re

import numpy as np
import torch

from .. import ecot
from ..layouts import box_centre
from .fitted import FittedHead

RELATION_FILE = "relation.safetensors"
LABEL_PX = 256
FEATURES = ("box_cx", "box_cy", "box_w", "box_h", "grip_x", "grip_y", "dx", "dy",
            "tcp_x_m", "tcp_y_m", "tcp_z_m", "carry")

_MOVE_TO = re.compile(r"^Move to the (.+?)\.?$")
# MOVE REASONING when it is a relation (sim_twin/annotate.py): "The X is <phrase> the gripper,
# so ...": `opening_text` writes its opening, `SAID` reads one back (the object, the phrase).
SAID = re.compile(r"^The (.+?) is (.+?) the gripper, so")
_CARRY = re.compile(r"^Move the .+? (?:to|over) the (.+?)\.?$")


def target_of(subtask: str) -> tuple[str, bool] | None:
    """(the object MOVE REASONING relates to the gripper, whether the subtask carries) for
    the subtasks whose MOVE REASONING is a relation ("Move to the X." -> X; "Move the X to /
    over the P." -> P), else None."""
    text = subtask.strip()
    m = _MOVE_TO.match(text)
    if m:
        return m.group(1), False
    m = _CARRY.match(text)
    return (m.group(1), True) if m else None


def _named(objects, name: str) -> list:
    """The boxes of `name` ("red cube") in VISIBLE OBJECTS' (name, box) pairs, whose names carry
    their article ("a red cube")."""
    return [b for n, b in objects if n in (name, "a " + name, "an " + name)]


def find_box(objects, name: str, gripper_px) -> tuple[int, int, int, int] | None:
    """The box of `name` in VISIBLE OBJECTS' (name, box) pairs; of two, the nearer the
    gripper's point."""
    boxes = _named(objects, name)
    if not boxes:
        return None
    g = np.asarray(gripper_px, float)
    return min(boxes, key=lambda b: float(np.abs(box_centre(b) - g).sum()))


# The twin-spatial suite's phrases (sim_twin/suites.py `SPATIAL`) pick one of two same-named
# objects by where it lies on the table: (the phrase, the candidate's score from its table
# position xy and the named reference object's, or None); the highest score is the one meant.
# Table positions are in metres up to a common offset (`table_xy`); the robot's base is at the
# origin, +x away from it and +y to its left.
_QUALIFIERS = (
    (re.compile(r"^(.+) on the left$"), lambda xy, ref: xy[1]),
    (re.compile(r"^(.+) on the right$"), lambda xy, ref: -xy[1]),
    (re.compile(r"^(.+) farther from the robot$"), lambda xy, ref: xy[0]),
    (re.compile(r"^(.+) closer to the robot$"), lambda xy, ref: -xy[0]),
    (re.compile(r"^(.+) next to the (.+)$"), lambda xy, ref: -float(np.linalg.norm(xy - ref))),
    (re.compile(r"^(.+) left of the (.+)$"), lambda xy, ref: xy[1] - ref[1]),
    (re.compile(r"^(.+) right of the (.+)$"), lambda xy, ref: ref[1] - xy[1]),
)


def fit_image_axes(gripper_px, tcp_xyz_m) -> np.ndarray | None:
    """The camera's affine fit, px ~ A @ [x, y, z, 1] (A: 2 x 4), from the labels' pairs of
    GRIPPER POSITION's first point and the TCP's position; None where the pairs do not
    tell the table's two axes apart (fewer than 8, or a degenerate fit)."""
    px, tcp = np.asarray(gripper_px, float), np.asarray(tcp_xyz_m, float)[:, :3]
    if len(px) < 8:
        return None
    a, *_ = np.linalg.lstsq(np.c_[tcp, np.ones(len(tcp))], px, rcond=None)
    a = a.T
    return a if np.linalg.cond(a[:, :2]) < 1e3 else None


def table_xy(box, image_from_tcp: np.ndarray) -> np.ndarray:
    """The table position (m, up to an offset common to all objects at one height) of `box`'s
    centre, through `fit_image_axes`' fit."""
    return np.linalg.solve(np.asarray(image_from_tcp, float)[:, :2], box_centre(box))


def pick_box(objects, name: str, gripper_px,
             image_from_tcp=None) -> tuple[int, int, int, int] | None:
    """`find_box`, and for a twin-spatial phrase ("red cube on the left") the box of the
    object the phrase picks out of two or more of that name, read through `image_from_tcp`
    (`fit_image_axes`). None where nothing of that name is in view, or the choice cannot be
    made: no fit, fewer than two candidates in view (the other may be hidden, so the one in
    view need not be the one meant), or the reference object out of view."""
    box = find_box(objects, name, gripper_px)
    if box is not None or image_from_tcp is None:
        return box
    for pattern, score in _QUALIFIERS:
        m = pattern.match(name)
        if m is None:
            continue
        candidates = _named(objects, m.group(1))
        if len(candidates) < 2:
            return None
        ref = None
        if pattern.groups == 2:
            ref_box = find_box(objects, m.group(2), gripper_px)
            if ref_box is None:
                return None
            ref = table_xy(ref_box, image_from_tcp)
        return max(candidates, key=lambda b: score(table_xy(b, image_from_tcp), ref))
    return None


def features(box, gripper_px, tcp_xyz_m, carry) -> np.ndarray:
    """`FEATURES` (float32) for one step, or for many: `box` [..., 4] (x1, y1, x2, y2 px),
    `gripper_px` [..., 2], `tcp_xyz_m` [..., 3+] and `carry` [...] broadcast alike."""
    b, g = np.asarray(box, np.float32), np.asarray(gripper_px, np.float32)
    tcp = np.asarray(tcp_xyz_m, np.float32)[..., :3]
    cx, cy = (b[..., 0] + b[..., 2]) / 2, (b[..., 1] + b[..., 3]) / 2
    s = float(LABEL_PX)
    cols = [cx / s, cy / s, (b[..., 2] - b[..., 0]) / s, (b[..., 3] - b[..., 1]) / s,
            g[..., 0] / s, g[..., 1] / s, (cx - g[..., 0]) / 64, (cy - g[..., 1]) / 64,
            tcp[..., 0], tcp[..., 1], tcp[..., 2],
            np.broadcast_to(np.asarray(carry, np.float32), cx.shape)]
    return np.stack(cols, -1).astype(np.float32)


class RelationHead(FittedHead):
    """An MLP from `features` to, per axis of `ecot.RELATION_PAIRS`, the negative side,
    neither, or the positive side (models/fitted.py)."""
    FILE, KEY, FEATURES = RELATION_FILE, "relation", FEATURES
    OUTPUTS, FIT = 3 * len(ecot.RELATION_PAIRS), "python -m agent.training.relation"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, len(FEATURES)] -> logits [B, axes, 3] (class 0: negative, 1: neither, 2: positive)."""
        return self.scores(x).view(len(x), len(ecot.RELATION_PAIRS), 3)

    @torch.no_grad()
    def sides(self, x: np.ndarray) -> tuple[int, ...]:
        """One step's features -> its side per axis (-1, 0, +1), for `ecot.relation_phrase`."""
        logits = self(torch.as_tensor(x, dtype=torch.float32)[None])[0]
        return tuple(int(c) - 1 for c in logits.argmax(-1))


def relation_opening(head: RelationHead, layout, subtask: str, proprio) -> str:
    """MOVE REASONING's opening for this frame's `layout` (the layout heads') under `subtask`
    (the trace's SUBTASK text), or "" where the decoder writes the step itself: a subtask
    with no relation, the target not among the heads' objects, no gripper point or no arm
    state (`proprio`: TCP x, y, z m first)."""
    target = target_of(subtask)
    if target is None or layout is None or layout.gripper_px is None or proprio is None:
        return ""
    name, carry = target
    box = pick_box(layout.objects, name, layout.gripper_px, head.image_from_tcp)
    if box is None:
        return ""
    sides = head.sides(features(box, layout.gripper_px, proprio, carry))
    return opening_text(name, ecot.relation_phrase(sides))


def opening_text(name: str, phrase: str) -> str:
    """"The red cube is below the gripper,": the opening `SAID` matches once the decoder
    has written " so ..." after it."""
    return f"The {name} is {phrase} the gripper,"
