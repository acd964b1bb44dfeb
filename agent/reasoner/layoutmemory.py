"""`LayoutMemory`: an object the layout heads lose while another of its name is still seen is
listed where it was last seen.

The layout heads (models/heads.py) read each frame on its own. The traces list every object on
the table, hidden or not (sim_twin/annotate.py), but the heads see only what the camera does:
the arm over a cube hides it. With two cubes of one name (twin-spatial's two red cubes) the
list then holds one red cube, the one the arm is not over, and the trace's "red cube on the
right" becomes the other one: the arm turns back to it (docs/training.md, session 44).

With `frames` = n > 0, a name listed the same number of times on each of the last n frames it
was written (memory included) keeps that count while at least one of its objects is still
seen: the written objects of the last frame farthest from any seen one are listed again, at
their last boxes, for up to `keep_frames` frames each. A name seen on no object is never kept
(the heads' one-off inventions of a name alone would otherwise last), and a name seen more
often takes the new count at once. n = 0 is off: each frame's heads as read.

One per scheduler, per episode: `reset()` at a new episode. Torch-free.
"""

from __future__ import annotations

import math
from collections import deque

from .layouts import Layout, box_centre

MAX_MEMORY_FRAMES = 20
KEEP_FRAMES = 100   # a kept object's frames at most (20 s at 5 Hz): longer than a grasp's


def _dist(a, b) -> float:
    (ax, ay), (bx, by) = box_centre(a), box_centre(b)
    return math.hypot(ax - bx, ay - by)


class LayoutMemory:
    def __init__(self, frames: int = 0, keep_frames: int = KEEP_FRAMES):
        if not 0 <= frames <= MAX_MEMORY_FRAMES:
            raise ValueError(f"layout memory frames must be within 0..{MAX_MEMORY_FRAMES}, "
                             f"got {frames}")
        if keep_frames < 1:
            raise ValueError(f"layout memory keep_frames must be >= 1, got {keep_frames}")
        self.frames, self.keep_frames = frames, keep_frames
        self.reset()

    def reset(self) -> None:
        # The written layouts of the last frames: [(name, box, frames since seen)].
        self._written: deque[list[tuple[str, tuple, int]]] = deque(maxlen=max(self.frames, 1))
        self.kept_objects = 0   # objects this episode listed from memory, summed over frames
        self.last_kept: tuple[tuple[str, tuple], ...] = ()  # those of the last `update`

    def update(self, layout: Layout | None) -> Layout | None:
        """This frame's layout as the trace lists it: the heads' `layout` with the objects kept."""
        if layout is None or self.frames == 0:
            self.last_kept = ()
            return layout
        seen = list(layout.objects)
        kept: list[tuple[str, tuple, int]] = []
        if len(self._written) == self.frames:
            last = self._written[-1]
            for name in dict.fromkeys(n for n, _, _ in last):
                now = [b for n, b in seen if n == name]
                want = min(sum(1 for n, _, _ in w if n == name) for w in self._written)
                if not now or want <= len(now):
                    continue
                gone = sorted((o for o in last if o[0] == name),
                              key=lambda o: -min(_dist(o[1], b) for b in now))
                kept += [(name, box, age + 1) for name, box, age in gone[:want - len(now)]
                         if age + 1 <= self.keep_frames]
        self._written.append([(n, b, 0) for n, b in seen] + kept)
        self.last_kept = tuple((n, b) for n, b, _ in kept)
        self.kept_objects += len(kept)
        if not kept:
            return layout
        # The heads list names in the traces' order, one name's objects left to right
        # (models/heads.py OrderedHeads); a kept object joins its name's seen ones.
        first = {n: i for i, (n, _) in reversed(list(enumerate(seen)))}
        objects = sorted([*seen, *self.last_kept], key=lambda nb: (first[nb[0]], nb[1][0]))
        return Layout(tuple(objects), layout.gripper_px)
