"""Frames for the policy: decode (JPEG or rgb8), resize to 224x224, and a latest-wins slot."""

from __future__ import annotations

import io
import threading
from dataclasses import dataclass

import numpy as np

SIZE_PX = 224


def to_rgb224(encoding: str, data: bytes, width: int, height: int) -> np.ndarray:
    """A color Frame's payload -> 224x224x3 uint8 (ValueError for depth or unknown encodings)."""
    from PIL import Image
    if encoding == "jpeg":
        img = Image.open(io.BytesIO(data)).convert("RGB")
    elif encoding == "rgb8":
        arr = np.frombuffer(data, dtype=np.uint8)
        if arr.size != width * height * 3:
            raise ValueError(f"rgb8 frame: {arr.size} bytes for {width}x{height}")
        img = Image.fromarray(arr.reshape(height, width, 3))
    else:
        raise ValueError(f"frame encoding {encoding!r}: the policy reads jpeg or rgb8 color")
    if img.size != (SIZE_PX, SIZE_PX):
        img = img.resize((SIZE_PX, SIZE_PX), Image.BILINEAR)
    return np.asarray(img, dtype=np.uint8)


@dataclass
class Slot:
    value: object = None
    version: int = 0


class Latest:
    """Keeps only the newest item; `take(newer_than)` waits for one newer than a version."""

    def __init__(self):
        self._slot, self._cond = Slot(), threading.Condition()
        self.dropped, self._taken = 0, 0

    def put(self, value) -> None:
        with self._cond:
            if self._slot.value is not None and self._slot.version > self._taken:
                self.dropped += 1  # overwritten before anyone took it
            self._slot = Slot(value, self._slot.version + 1)
            self._cond.notify_all()

    def take(self, newer_than: int, timeout_s: float) -> tuple[object, int] | None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._slot.version > newer_than, timeout_s):
                return None
            self._taken = self._slot.version
            return self._slot.value, self._slot.version

    def peek(self):
        with self._cond:
            return self._slot.value
