"""`Layout`: what the layout heads (models/heads.py) read off one frame, VISIBLE OBJECTS' boxes
and the gripper's pixel, in the traces' 256 x 256 label frame. Torch-free: the layout memory
(layoutmemory.py) and the checks handle it without the model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LABEL_PX = 256       # the traces' pixel frame


def box_centre(box) -> np.ndarray:
    """A box's (x1, y1, x2, y2) centre (x, y), floats."""
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2], float)


@dataclass(frozen=True)
class Layout:
    objects: tuple[tuple[str, tuple[int, int, int, int]], ...]  # (name, (x1, y1, x2, y2)) px
    gripper_px: tuple[int, int] | None                          # the TCP's pixel (x, y)

    def visible_text(self) -> str:
        """VISIBLE OBJECTS' content, as the traces write it: `a bowl [x1, y1, x2, y2], ...`."""
        return ", ".join(f"{name} [{', '.join(str(v) for v in box)}]" for name, box in self.objects)

    def gripper_prefix(self) -> str:
        """GRIPPER POSITION's first point, the opening of its list: `[x, y,` (the decoder
        writes the path's next points after it: ` x2, y2, ...]`; the byte-level BPE has the
        space on the next number, so this is a token prefix of the whole list); empty when
        the gripper was not seen."""
        if self.gripper_px is None:
            return ""
        return f"[{self.gripper_px[0]}, {self.gripper_px[1]},"

    def gripper_text(self) -> str:
        """GRIPPER POSITION's whole content for a checkpoint trained on the gripper's place
        alone (`"gripper_points": 1`): `[x, y]`; empty when the gripper was not seen."""
        if self.gripper_px is None:
            return ""
        return f"[{self.gripper_px[0]}, {self.gripper_px[1]}]"
