"""The layout heads' own reading of recorded frames, for the head fits' `--boxes heads`.

The relation and stage heads (agent/training/relation.py, stage.py) are fitted on the labels'
boxes and gripper point, jittered by ~2 px, but deployed on what the layout heads read. Near
the gripper the two differ by more, and not at random: the hand hides part of the object it
reaches for, and twin-v4's heads place a red cube 1-2 cm beside the gripper "at the gripper"
(its box moved 4-6 px towards it), so the relation head says "stop" or "close" where the label
says "move forward" (docs/training.md, session 45). With `--boxes heads` the fits read
VISIBLE OBJECTS and GRIPPER POSITION's first point off the checkpoint's tower and layout
heads for every recorded frame, keeping the labels' sides and plan steps as targets: each head
learns the mapping from what it will be shown.

Reading a frame costs a tower pass and the heads' grouping (~30-80 ms on this host's CPU), so
each episode file's layouts are cached under `cache_dir` (default: the agent's cache,
$ECOT_CACHE_DIR or ~/.cache/ecot-agent, in `heads-read/`), keyed by the tower's and the heads'
weights and by the file's path, size and time.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

from agent.reasoner import ecot
from agent.reasoner.layouts import Layout

BATCH = 64


def weights_key(ckpt: Path) -> str:
    """A key of the tower's and the layout heads' weights (what the reading depends on)."""
    h = hashlib.sha1()
    for name in ("vision.safetensors", "heads.safetensors"):
        h.update((ckpt / name).read_bytes())
    return h.hexdigest()[:16]


def with_layout(trace: dict, layout: Layout) -> dict:
    """The trace {tag: text} with VISIBLE OBJECTS and GRIPPER POSITION as `layout` has them
    (the point alone: the fits read the first point only; none where the gripper was unseen)."""
    out = dict(trace)
    out[ecot.VISIBLE] = layout.visible_text()
    out[ecot.GRIPPER] = layout.gripper_text()
    return out


class HeadsReader:
    """`of_file(path) -> [Layout]`: the checkpoint's layout heads on each frame of one recorded
    episode file, in frame order."""

    def __init__(self, ckpt: str | Path, cache_dir: str | Path | None = None,
                 progress: bool = True):
        self.ckpt = Path(ckpt)
        if not (self.ckpt / "heads.safetensors").is_file():
            raise ValueError(f"--checkpoint {self.ckpt}: no layout heads (heads.safetensors) "
                             "to read the frames with; --boxes labels needs none")
        if cache_dir is None:
            from agent.reasoner.checkpoints import default_cache_dir
            cache_dir = default_cache_dir() / "heads-read"
        self.cache = Path(cache_dir) / weights_key(self.ckpt)
        self.progress = progress
        self._model = None
        self.read_frames = 0  # frames read through the tower (not from the cache)

    def _load(self):
        import torch
        from agent.reasoner.models.heads import LayoutHeads
        from agent.reasoner.models.twin import TwinPolicy, preprocess
        model = TwinPolicy.load(self.ckpt, torch.float32)
        self._model = (model.vision, LayoutHeads.load(self.ckpt), preprocess)

    def _cache_file(self, path: Path) -> Path:
        st = path.stat()
        key = hashlib.sha1(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode())
        return self.cache / f"{key.hexdigest()[:20]}.json"

    def of_file(self, path: str | Path) -> list[Layout]:
        path = Path(path)
        cached = self._cache_file(path)
        if cached.is_file():
            return [Layout(tuple((n, tuple(b)) for n, b in objects),
                           None if grip is None else tuple(grip))
                    for objects, grip in json.loads(cached.read_text())]
        layouts = self._read(path)
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_name(cached.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps([[list(lay.objects), lay.gripper_px] for lay in layouts]))
        tmp.replace(cached)  # whole or not at all
        return layouts

    def _read(self, path: Path) -> list[Layout]:
        import pyarrow.parquet as pq
        import torch
        from tqdm import tqdm
        from .data import IMAGE_KEY, decode_image
        if self._model is None:
            self._load()
        tower, heads, preprocess = self._model
        blobs = pq.read_table(path, columns=[IMAGE_KEY]).column(IMAGE_KEY).to_pylist()
        out: list[Layout] = []
        bar = tqdm(total=len(blobs), desc=f"heads on {path.name}", disable=not self.progress,
                   file=sys.stderr, mininterval=1.0, leave=False)
        for i in range(0, len(blobs), BATCH):
            rgbs = [decode_image(b["bytes"] if isinstance(b, dict) else b)
                    for b in blobs[i:i + BATCH]]
            with torch.no_grad():
                tokens = tower(torch.cat([preprocess(r, torch.float32) for r in rgbs]))
            out.extend(heads.read(tokens[j]) for j in range(len(rgbs)))
            bar.update(len(rgbs))
        bar.close()
        self.read_frames += len(out)
        return out

