"""Frames for benchmarks: a fixed synthetic episode, a static scene, or a directory of images."""

from __future__ import annotations

from pathlib import Path

import numpy as np

FRAME_SETS = ("synthetic", "static")


def synthetic(n: int, seed: int = 0, moving: bool = True) -> list[np.ndarray]:
    """A tabletop: background, three blocks, and a gripper square that moves toward a block."""
    rng = np.random.default_rng(seed)
    base = np.zeros((224, 224, 3), np.uint8)
    base[:] = (150, 130, 110)
    base[150:] = (110, 90, 70)
    base += rng.integers(0, 12, base.shape, dtype=np.uint8)
    for (y, x), color in zip([(160, 40), (170, 120), (150, 180)],
                             [(200, 40, 40), (40, 160, 60), (40, 60, 200)]):
        base[y:y + 24, x:x + 24] = color
    out = []
    for t in range(n):
        f = base.copy()
        dy, dx = (2 * t, 3 * t) if moving else (0, 0)
        y, x = 40 + dy % 100, 60 + dx % 120
        f[y:y + 20, x:x + 30] = (230, 230, 230)
        out.append(f)
    return out


def load_frames(spec: str, n: int, seed: int = 0) -> list[np.ndarray]:
    """`synthetic` | `static` | a directory of .png/.jpg frames (sorted, cycled to n)."""
    if spec in FRAME_SETS:
        return synthetic(n, seed, moving=spec == "synthetic")
    from .frames import to_rgb224
    files = sorted(p for p in Path(spec).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise FileNotFoundError(f"--frames {spec}: no .png/.jpg files there")
    frames = []
    for p in files[:n]:
        from PIL import Image
        img = Image.open(p).convert("RGB")
        frames.append(to_rgb224("rgb8", img.tobytes(), img.width, img.height))
    return [frames[i % len(frames)] for i in range(n)]
