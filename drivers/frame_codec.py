"""Wire encodings of captured images: color as JPEG (Pillow) or raw rgb8, depth as raw z16
(little-endian uint16, `depth_scale_m` per unit). Pure functions, no bus."""

from __future__ import annotations

import io

import numpy as np


def encode_color(rgb: np.ndarray, encoding: str, jpeg_quality: int = 90) -> bytes:
    """`rgb` (H, W, 3) uint8 as `jpeg` or `rgb8` bytes."""
    if encoding == "rgb8":
        return np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()
    if encoding != "jpeg":
        raise ValueError(f"unknown color encoding {encoding!r}; use jpeg or rgb8")
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=jpeg_quality)
    return buf.getvalue()


def decode_color(data: bytes, encoding: str, width: int, height: int) -> np.ndarray:
    if encoding == "rgb8":
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def encode_depth(depth: np.ndarray) -> bytes:
    return np.ascontiguousarray(depth, dtype="<u2").tobytes()


def decode_depth(data: bytes, width: int, height: int) -> np.ndarray:
    return np.frombuffer(data, "<u2").reshape(height, width)
