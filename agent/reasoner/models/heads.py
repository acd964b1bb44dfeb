"""The layout heads: VISIBLE OBJECTS and the gripper's pixel read off the vision tower's tokens
by four linear heads, instead of written by the decoder.

The decoder learns each seen layout's boxes rather than reading them off the tower (docs/
training.md, session 23), while the tower's own linear point head places them on new layouts to
~2 px. A checkpoint that ships `heads.safetensors` (written by the trainer from its auxiliary
heads, agent/training/aux.py) can have the reasoner write those numbers from the heads:

- the box head: per image token, which object class's box covers that patch (the smallest one),
  or the gripper's pixel, or none;
- the point head: per token and class, that class's box centre (or the gripper's pixel) from
  the token's centre, in cells;
- the extent head: per token and class, that box's half width and height, in cells;
- the near head: per token and class, whether that class's point is within a cell of it (the
  patches the point head answers for), several classes at once.

`LayoutHeads.read` turns one frame's tokens into a `Layout`. The patches the box head gives a
class, and those the near head puts near it (the box head names one class a patch, so the
second of two cubes in one cell is the near head's to see), vote for its centre (patch centre +
offset); votes within `MERGE_PX` of a group's first (the box head's patches first, then the
surest) join it (two red cubes are two groups), at their mean weighted by the near head's
probability, the box the centre +- the median extent. A group with none of the box head's
patches is an object only when its near weight is `NEAR_WEIGHT` or more and no kept object of
that name is within `SUPPRESS_PX`: a patch a cell away places the centre less well, and alone
its vote would list one cube twice. The gripper is the patch the box head is surest of for it.

On 96 held-out steps (`python -m agent.training.metrics --heads`, session 24) the box head
alone found 73 % of the small objects and 81 % of the bowls and plates; with the near head
~80 % and ~98 %, at 14 % listed objects that are not there (8 % alone).
Boxes and points are in the 256 x 256 label frame, as the traces' (sim_twin/annotate.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..layouts import LABEL_PX, Layout  # noqa: F401 (Layout re-exported)
from .parts import load_part, save_part

HEADS_FILE = "heads.safetensors"
MERGE_PX = 10.0      # a class's centre votes closer than this are one object
NEAR_P = 0.5         # a patch votes for a class when the near head gives it this or more
NEAR_WEIGHT = 2.0    # a group of the near head's patches alone: its least summed probability
SUPPRESS_PX = 36.0   # ... and no kept object of its name this close (about a cell)
GRIPPER_CLASS = "the gripper"  # the box head's class for the TCP's pixel (last of `classes`)


class LayoutHeads(nn.Module):
    PARTS = ("box", "points", "extent", "near")

    def __init__(self, width: int, classes: list[str], grid: int, near: bool = True):
        super().__init__()
        if not classes or classes[-1] != GRIPPER_CLASS:
            raise ValueError(f"layout heads: the last class must be {GRIPPER_CLASS!r}, got "
                             f"{classes[-1:]!r}")
        self.classes, self.grid = list(classes), int(grid)
        k = len(classes)
        self.box = nn.Linear(width, k + 1)
        self.points = nn.Linear(width, 2 * k)
        self.extent = nn.Linear(width, 2 * k)
        # Heads exported before the near head read the box head's one class a patch instead.
        self.near = nn.Linear(width, k) if near else None

    @property
    def cell_px(self) -> float:
        return LABEL_PX / self.grid

    @torch.no_grad()
    def read(self, tokens: torch.Tensor) -> Layout:
        """One frame's tower tokens [P, width] (P = grid * grid, row-major) -> its `Layout`."""
        if tokens.dim() != 2 or tokens.shape[0] != self.grid ** 2:
            raise ValueError(f"layout heads: tokens {tuple(tokens.shape)}, expected "
                             f"[{self.grid ** 2}, width]")
        tokens = tokens.float()
        prob = self.box(tokens).softmax(-1).numpy()             # [P, K + 1]
        pts = self.points(tokens).reshape(len(tokens), -1, 2).numpy()
        ext = self.extent(tokens).reshape(len(tokens), -1, 2).numpy()
        rows, cols = np.divmod(np.arange(len(tokens)), self.grid)
        centres = np.stack([(cols + 0.5), (rows + 0.5)], 1) * self.cell_px
        boxed = prob.argmax(-1)[:, None] == np.arange(1, len(self.classes) + 1)  # [P, K]
        if self.near is not None:
            score = torch.sigmoid(self.near(tokens)).numpy()     # [P, K]
            member = boxed | (score >= NEAR_P)
        else:  # one class a patch, the box head's
            score, member = prob[:, 1:], boxed
        objects = []
        for c, name in enumerate(self.classes[:-1], start=1):
            seeds = np.flatnonzero(member[:, c - 1])
            seeds = seeds[np.lexsort((-score[seeds, c - 1], ~boxed[seeds, c - 1]))]
            votes = centres + pts[:, c - 1] * self.cell_px
            groups: list[list[int]] = []
            for p in seeds:  # greedy: the box head's patches first, then the surest
                for g in groups:
                    if np.hypot(*(votes[p] - votes[g[0]])) < MERGE_PX:
                        g.append(p)
                        break
                else:
                    groups.append([p])
            kept: list[np.ndarray] = []
            for g in groups:
                xy = np.average(votes[g], axis=0, weights=score[g, c - 1] + 1e-6)
                if not boxed[g, c - 1].any() and (
                        score[g, c - 1].sum() < NEAR_WEIGHT
                        or any(np.hypot(*(xy - k)) < SUPPRESS_PX for k in kept)):
                    continue
                kept.append(xy)
                half = np.maximum(np.median(ext[g, c - 1], 0) * self.cell_px, 1.0)
                box = np.clip(np.round([*(xy - half), *(xy + half)]), 0, LABEL_PX - 1).astype(int)
                objects.append((name, tuple(int(v) for v in box)))
        g_cls = len(self.classes)
        p = int(prob[:, g_cls].argmax())
        grip = np.clip(np.round(centres[p] + pts[p, g_cls - 1] * self.cell_px), 0, LABEL_PX - 1)
        return Layout(tuple(objects), (int(grip[0]), int(grip[1])))

    # -- persistence ------------------------------------------------------------------------

    def save(self, ckpt_dir: str | Path, order: list[str] | None = None) -> None:
        """Writes `heads.safetensors` and config.json's "heads" entry into a checkpoint.
        `order`: the object classes in the order the traces list them (the decoder was trained
        on that order; `Layout.objects` is sorted by it)."""
        save_part(ckpt_dir, HEADS_FILE, self, "heads",
                  {"classes": self.classes, "grid": self.grid, "width": int(self.box.in_features),
                   "order": list(order or self.classes[:-1])})

    @classmethod
    def load(cls, ckpt_dir: str | Path) -> "OrderedHeads | None":
        """The checkpoint's layout heads, or None where it has none."""
        part = load_part(ckpt_dir, HEADS_FILE, "heads")
        if part is None:
            return None
        meta, state = part
        heads = cls(meta["width"], meta["classes"], meta["grid"], near="near.weight" in state)
        heads.load_state_dict(state)
        return OrderedHeads(heads.eval(), meta.get("order", meta["classes"][:-1]))


class OrderedHeads:
    """Layout heads with the traces' listing order: what the reasoner and the checks use."""

    def __init__(self, heads: LayoutHeads, order: list[str]):
        self.heads, self.rank = heads, {n: i for i, n in enumerate(order)}

    def read(self, tokens: torch.Tensor) -> Layout:
        lay = self.heads.read(tokens)
        objects = sorted(lay.objects, key=lambda nb: (self.rank.get(nb[0], len(self.rank)),
                                                      nb[1][0]))
        return Layout(tuple(objects), lay.gripper_px)
