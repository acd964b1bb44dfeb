"""Demonstrations on disk in the LeRobotDataset v2.1 layout (one parquet file per episode), plus
OpenVLA's `dataset_statistics.json`:

    DIR/data/chunk-000/episode_000000.parquet   one row per policy step (images JPEG-encoded)
    DIR/meta/info.json                          features, fps, totals (LeRobot v2.1)
    DIR/meta/tasks.jsonl                        task_index -> instruction
    DIR/meta/episodes.jsonl                     one line per completed episode
    DIR/meta/episodes_stats.jsonl               per-episode feature statistics (LeRobot v2.1)
    DIR/meta/stats.json                         aggregated statistics (LeRobot)
    DIR/dataset_statistics.json                 {name: {"action": {..., "q01", "q99", "mask"},
                                                        "proprio": {...}, ...}} (OpenVLA)

Crash safety: an episode's parquet is written to a temporary file, fsynced and renamed into
place, and only then is its line appended to episodes.jsonl (fsynced) and the metadata rewritten
(each atomically). A killed writer leaves every completed episode readable; `load_*` trust the
parquet files that exist, and a restarted writer resumes after the last complete one.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CODEBASE_VERSION = "v2.1"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
IMAGE_KEY, IMAGE_224_KEY = "observation.images.front", "observation.images.front_224"
STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
ACTION_MASK = [True] * 6 + [False]  # OpenVLA: the gripper is not normalised


@dataclass
class EpisodeData:
    """One recorded episode, as the recorder hands it to the writer."""
    task: str  # the task id (`<suite>/<task>`)
    instruction: str
    seed: int
    images_jpeg: list[bytes]  # camera size
    images_224_jpeg: list[bytes]
    state: np.ndarray  # (T, 7) float32
    action: np.ndarray  # (T, 7) float32: the label (the expert's clean action)
    action_executed: np.ndarray  # (T, 7): what ran (noise injected)
    reasoning: list[str]
    phase: list[str]
    image_stats: dict  # key -> {"mean", "std", "min", "max"} per channel, values in [0, 1]
    extra: dict
    # a policy rollout's own trace per step ("" where the expert acted): POLICY_REASONING_KEY
    policy_reasoning: list[str] | None = None


POLICY_REASONING_KEY = "policy.reasoning"  # in the datasets of `record --policy` only


def features(width: int, height: int, policy_reasoning: bool = False) -> dict:
    img = {"dtype": "image", "names": ["height", "width", "channel"]}
    return {
        IMAGE_KEY: dict(img, shape=[height, width, 3]),
        IMAGE_224_KEY: dict(img, shape=[224, 224, 3]),
        "observation.state": {"dtype": "float32", "shape": [7], "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": [7], "names": ACTION_NAMES},
        "action.executed": {"dtype": "float32", "shape": [7], "names": ACTION_NAMES},
        "reasoning": {"dtype": "string", "shape": [1], "names": None},
        "language_instruction": {"dtype": "string", "shape": [1], "names": None},
        "expert.phase": {"dtype": "string", "shape": [1], "names": None},
        **{k: {"dtype": t, "shape": [1], "names": None} for k, t in (
            ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
            ("index", "int64"), ("task_index", "int64"), ("next.done", "bool"))},
        **({POLICY_REASONING_KEY: {"dtype": "string", "shape": [1], "names": None}}
           if policy_reasoning else {}),
    }


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _append_line(path: Path, obj: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(obj) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _read_lines(path: Path) -> list[dict]:
    """JSON lines; a torn last line (a kill mid-write) is ignored."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            break
    return out


def _feature_stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(),
            "max": x.max(0).tolist(), "count": [int(len(x))]}


def openvla_stats(actions: np.ndarray, states: np.ndarray, n_episodes: int) -> dict:
    def stats(x, mask=None):
        d = {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "max": x.max(0).tolist(),
             "min": x.min(0).tolist(), "q01": np.quantile(x, 0.01, axis=0).tolist(),
             "q99": np.quantile(x, 0.99, axis=0).tolist()}
        if mask is not None:
            d["mask"] = mask
        return d
    return {"action": stats(actions, ACTION_MASK), "proprio": stats(states),
            "num_transitions": int(len(actions)), "num_trajectories": int(n_episodes)}


class DatasetWriter:
    """Writes episodes in index order; `next_index` is where a restarted writer resumes.
    `policy_reasoning`: every episode carries the policy's own traces (POLICY_REASONING_KEY)."""

    def __init__(self, root: str | Path, name: str, fps: float, width: int, height: int,
                 tasks: list[str], robot_type: str = "franka_panda",
                 policy_reasoning: bool = False):
        self.root, self.name, self.fps = Path(root), name, fps
        self.policy_reasoning = policy_reasoning
        self.width, self.height, self.robot_type = width, height, robot_type
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        for tmp in self.root.rglob("*.tmp"):
            tmp.unlink()
        self.episodes = [e for e in _read_lines(self._meta("episodes.jsonl"))
                         if self.episode_path(e["episode_index"]).exists()]
        # Ordered writes: the complete episodes are the prefix 0..n-1.
        self.episodes = [e for i, e in enumerate(self.episodes) if e["episode_index"] == i]
        self._rewrite_lines("episodes.jsonl", self.episodes)
        for path in episode_paths(self.root)[len(self.episodes):]:
            path.unlink()  # renamed in, but killed before its line: recorded again
        kept = {e["episode_index"] for e in self.episodes}
        self._rewrite_lines("episodes_stats.jsonl", [
            e for e in _read_lines(self._meta("episodes_stats.jsonl")) if e["episode_index"] in kept])
        known = [t["task"] for t in _read_lines(self._meta("tasks.jsonl"))]
        self.tasks = known + [t for t in tasks if t not in known]
        self._rewrite_lines("tasks.jsonl", [{"task_index": i, "task": t}
                                            for i, t in enumerate(self.tasks)])
        self._actions, self._states = [], []
        for e in self.episodes:
            table = read_table(self.episode_path(e["episode_index"]), ["action", "observation.state"])
            self._actions.append(np.stack(table["action"]))
            self._states.append(np.stack(table["observation.state"]))
        self._write_meta()

    def _meta(self, name: str) -> Path:
        return self.root / "meta" / name

    def _rewrite_lines(self, name: str, rows: list[dict]) -> None:
        _atomic_write(self._meta(name), "".join(json.dumps(r) + "\n" for r in rows).encode())

    @property
    def next_index(self) -> int:
        return len(self.episodes)

    @property
    def total_frames(self) -> int:
        return sum(e["length"] for e in self.episodes)

    def episode_path(self, index: int) -> Path:
        return self.root / DATA_PATH.format(episode_chunk=index // CHUNK_SIZE, episode_index=index)

    def write(self, ep: EpisodeData) -> int:
        """Appends `ep` as the next episode; returns its index."""
        import pyarrow as pa
        import pyarrow.parquet as pq
        index, n, start = self.next_index, len(ep.action), self.total_frames
        task_index = self.tasks.index(ep.instruction)
        if (ep.policy_reasoning is not None) != self.policy_reasoning:
            state = "missing" if self.policy_reasoning else "given"
            raise ValueError(f"episode {index}: policy traces {state} for a writer with "
                             f"policy_reasoning={self.policy_reasoning}")
        if ep.policy_reasoning is not None and len(ep.policy_reasoning) != n:
            raise ValueError(f"episode {index}: {len(ep.policy_reasoning)} policy traces for "
                             f"{n} steps")
        vec = lambda a: pa.array(list(np.asarray(a, np.float32)), pa.list_(pa.float32(), 7))
        img = lambda blobs: pa.array([{"bytes": b, "path": None} for b in blobs],
                                     pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        table = pa.table({
            IMAGE_KEY: img(ep.images_jpeg), IMAGE_224_KEY: img(ep.images_224_jpeg),
            "observation.state": vec(ep.state), "action": vec(ep.action),
            "action.executed": vec(ep.action_executed),
            "reasoning": pa.array(ep.reasoning, pa.string()),
            "language_instruction": pa.array([ep.instruction] * n, pa.string()),
            "expert.phase": pa.array(ep.phase, pa.string()),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / np.float32(self.fps)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, index, np.int64)),
            "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
            "task_index": pa.array(np.full(n, task_index, np.int64)),
            "next.done": pa.array(np.arange(n) == n - 1),
            **({POLICY_REASONING_KEY: pa.array(ep.policy_reasoning, pa.string())}
               if ep.policy_reasoning is not None else {}),
        })
        path = self.episode_path(index)
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        pq.write_table(table, buf, compression="zstd")
        _atomic_write(path, buf.getvalue())
        meta = {"episode_index": index, "tasks": [ep.instruction], "length": n,
                "twin_task": ep.task, "seed": ep.seed, **ep.extra}
        stats = {"observation.state": _feature_stats(ep.state), "action": _feature_stats(ep.action),
                 **ep.image_stats}
        _append_line(self._meta("episodes_stats.jsonl"), {"episode_index": index, "stats": stats})
        _append_line(self._meta("episodes.jsonl"), meta)
        self.episodes.append(meta)
        self._actions.append(np.asarray(ep.action, np.float32))
        self._states.append(np.asarray(ep.state, np.float32))
        self._write_meta()
        return index

    def _write_meta(self) -> None:
        n = len(self.episodes)
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
                "total_episodes": n, "total_frames": self.total_frames,
                "total_tasks": len(self.tasks), "total_videos": 0,
                "total_chunks": (n + CHUNK_SIZE - 1) // CHUNK_SIZE, "chunks_size": CHUNK_SIZE,
                "fps": self.fps, "splits": {"train": f"0:{n}"}, "data_path": DATA_PATH,
                "video_path": None, "dataset_name": self.name,
                "features": features(self.width, self.height, self.policy_reasoning)}
        _atomic_write(self._meta("info.json"), json.dumps(info, indent=2).encode())
        if not n:
            return
        actions, states = np.concatenate(self._actions), np.concatenate(self._states)
        _atomic_write(self.root / "dataset_statistics.json", json.dumps(
            {self.name: openvla_stats(actions, states, n)}, indent=2).encode())
        _atomic_write(self._meta("stats.json"), json.dumps(
            {"action": _feature_stats(actions), "observation.state": _feature_stats(states)},
            indent=2).encode())


def read_table(path: Path, columns: list[str] | None = None) -> dict:
    import pyarrow.parquet as pq
    return pq.read_table(path, columns=columns).to_pydict()


def episode_paths(root: str | Path) -> list[Path]:
    """The complete episodes' files, in index order (the files that exist are the truth)."""
    return sorted(Path(root).glob("data/chunk-*/episode_*.parquet"))


def decode_jpeg(blob: bytes) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"), dtype=np.uint8)


def normalize_actions(action: np.ndarray, stats: dict) -> np.ndarray:
    """OpenVLA's BOUNDS_Q99: 2 (a - q01) / (q99 - q01) - 1 clipped to [-1, 1] where `mask`
    (`ActionStats.normalize`)."""
    from agent.reasoner.actions import ActionStats  # numpy only
    return ActionStats.from_dict(stats).normalize(action)


def load_episode(root: str | Path, index: int, images: bool = True) -> dict:
    """One episode as arrays: images (T, H, W, 3) and images_224 (T, 224, 224, 3) uint8, state and
    action (T, 7) float32, action_normalized (with dataset_statistics.json), reasoning (T strings),
    instruction."""
    root = Path(root)
    path = root / DATA_PATH.format(episode_chunk=index // CHUNK_SIZE, episode_index=index)
    cols = None if images else ["observation.state", "action", "reasoning", "language_instruction",
                                "expert.phase"]
    t = read_table(path, cols)
    stats = json.loads((root / "dataset_statistics.json").read_text())
    action = np.asarray(t["action"], np.float32)
    out = {"state": np.asarray(t["observation.state"], np.float32), "action": action,
           "action_normalized": normalize_actions(action, next(iter(stats.values()))["action"]),
           "reasoning": t["reasoning"], "instruction": t["language_instruction"][0],
           "phase": t["expert.phase"]}
    if images:
        out["images"] = np.stack([decode_jpeg(x["bytes"]) for x in t[IMAGE_KEY]])
        out["images_224"] = np.stack([decode_jpeg(x["bytes"]) for x in t[IMAGE_224_KEY]])
    return out


def load_episode_meta(root: str | Path) -> list[dict]:
    """The complete episodes' lines of meta/episodes.jsonl, in index order (one per file of
    `episode_paths`)."""
    lines = {e["episode_index"]: e for e in _read_lines(Path(root) / "meta" / "episodes.jsonl")}
    out = []
    for path in episode_paths(root):
        index = int(path.stem.rsplit("_", 1)[1])
        if index not in lines:
            raise ValueError(f"{path}: no line for episode {index} in meta/episodes.jsonl")
        out.append(lines[index])
    return out


def load_reasoning(root: str | Path) -> list[list[str]]:
    """Every complete episode's reasoning strings (no images decoded)."""
    return [read_table(p, ["reasoning"])["reasoning"] for p in episode_paths(root)]
