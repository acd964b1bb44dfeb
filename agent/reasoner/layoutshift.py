"""The layout heads read over shifted copies of the frame (`policy.heads_shift_px`).

A layout head places each object's centre and the gripper's pixel to a fraction of its 32 px
patch, and the error moves with where the object falls in its patch: on twin-v4's own rollouts
it put the move-to target more than 4 px (about 2 cm) off its label, relative to the gripper, on
about half of the frames near the gripper (docs/training.md, session 47). Read again on copies
of the frame moved a few pixels diagonally (up-left, up-right, down-left, down-right), each
object falls elsewhere in its patch, and the five readings' mean is nearer the label: 31 % of
those frames off by more than 4 px at 5 px (a 3 x 3 grid's eight copies: 29 %). It solved no
more layouts in the in-process loop, though: on a new layout most of the error is the same in
every reading (the same session), so it is off by default.

The frame's own reading decides which objects there are and their boxes' sizes; the shifted
readings only move the centres: each of the frame's objects takes the mean of its own centre and
the nearest same-name centre of each shifted reading within `MERGE_PX` (moved back by the
shift), and the gripper the mean of the readings' gripper pixels. Torch-free: the model loader
(models/load.py) runs the tower on the copies.
"""

from __future__ import annotations

import numpy as np

from .layouts import LABEL_PX, Layout, box_centre

MAX_SHIFT_PX = 12    # policy.heads_shift_px's most (the training's shifts go to 8 px; ~a third
                     # of a 32 px patch)
MERGE_PX = 10.0      # a shifted reading's centre further than this from the object's is another's


def shift_moves(shift_px: int) -> list[tuple[int, int]]:
    """The content moves (dx, dy) in image pixels of the readings: (0, 0) first (the frame
    itself), then the four diagonal ones at +-`shift_px`; [(0, 0)] alone for 0."""
    if not 0 <= shift_px <= MAX_SHIFT_PX:
        raise ValueError(f"heads_shift_px {shift_px}: must be within 0..{MAX_SHIFT_PX} px "
                         "(0: the frame's own reading alone)")
    if shift_px == 0:
        return [(0, 0)]
    s = int(shift_px)
    return [(0, 0)] + [(dx, dy) for dy in (-s, s) for dx in (-s, s)]


def shift_image(rgb: np.ndarray, move: tuple[int, int]) -> np.ndarray:
    """`rgb` (H x W x C) with its content moved by `move` = (dx, dy) pixels, the edge rows and
    columns repeated into the space it leaves, the size kept (the training's shift augmentation,
    agent/training/data.py `augment_image`)."""
    dx, dy = int(move[0]), int(move[1])
    h, w = rgb.shape[:2]
    p = max(abs(dx), abs(dy))
    if p == 0:
        return np.ascontiguousarray(rgb)
    padded = np.pad(rgb, ((p, p), (p, p), (0, 0)), mode="edge")
    return np.ascontiguousarray(padded[p - dy:p - dy + h, p - dx:p - dx + w])


def fuse(layouts: list[Layout], moves: list[tuple[int, int]], label_per_image_px: float) -> Layout:
    """One `Layout` from the readings of the shifted copies (`layouts[i]` read from the copy
    moved by `moves[i]` image pixels; `layouts[0]` the frame itself, `moves[0]` = (0, 0)).
    `label_per_image_px`: label-frame pixels per image pixel (256 / 224 for the twin)."""
    if len(layouts) != len(moves) or not layouts or tuple(moves[0]) != (0, 0):
        raise ValueError("fuse: one reading a move, the frame's own (0, 0) first")
    offsets = [np.array(m, dtype=float) * label_per_image_px for m in moves]
    base = layouts[0]
    objects = []
    for name, box in base.objects:
        c0 = box_centre(box)
        found = [c0]
        for lay, off in zip(layouts[1:], offsets[1:]):
            near = [box_centre(b) - off for n, b in lay.objects if n == name]
            if near:
                best = min(near, key=lambda c: float(np.hypot(*(c - c0))))
                if np.hypot(*(best - c0)) < MERGE_PX:
                    found.append(best)
        shift = np.mean(found, axis=0) - c0
        moved = np.round(np.array(box, dtype=float) + np.tile(shift, 2))
        objects.append((name, tuple(int(v) for v in np.clip(moved, 0, LABEL_PX - 1))))
    grips = [np.array(lay.gripper_px, dtype=float) - off
             for lay, off in zip(layouts, offsets) if lay.gripper_px is not None]
    grip = None
    if base.gripper_px is not None:
        g = np.clip(np.round(np.mean(grips, axis=0)), 0, LABEL_PX - 1)
        grip = (int(g[0]), int(g[1]))
    return Layout(tuple(objects), grip)
