"""OpenVLA action tokens and un-normalisation (numpy only).

256 uniform bins over [-1, 1]; token id = vocab_size - digitize(a, bins), so the actions occupy the
last 256 ids of the tokenizer's vocabulary (31744..31999 for Llama-2's 32000). Un-normalisation
uses the dataset's q01/q99: `0.5 * (a + 1) * (q99 - q01) + q01` where `mask` is true (the first 6
dimensions); the gripper is left as decoded (ECoT/OpenVLA behaviour).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ACTION_DIM = 7
N_BINS = 256


@dataclass(frozen=True)
class ActionTokenizer:
    # The tokenizer's vocabulary size (not the model's padded embedding size).
    vocab_size: int
    n_bins: int = N_BINS

    @property
    def bins(self) -> np.ndarray:
        return np.linspace(-1.0, 1.0, self.n_bins)

    @property
    def centers(self) -> np.ndarray:
        b = self.bins
        return (b[:-1] + b[1:]) / 2.0

    @property
    def first_id(self) -> int:
        """The lowest action token id."""
        return self.vocab_size - self.n_bins

    def is_action(self, token_id: int) -> bool:
        return self.first_id <= token_id < self.vocab_size

    def encode(self, action: np.ndarray) -> list[int]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return (self.vocab_size - np.digitize(a, self.bins)).astype(int).tolist()

    def decode(self, token_ids) -> np.ndarray:
        """Normalised actions in [-1, 1] for the action ids; EOS must already be stripped."""
        ids = np.asarray(token_ids, dtype=np.int64)
        idx = np.clip(self.vocab_size - ids - 1, 0, self.centers.shape[0] - 1)
        return self.centers[idx]


def action_ids_from_generated(generated: list[int], eos_ids: set[int],
                              dim: int = ACTION_DIM) -> list[int]:
    """The last `dim` ids of a generation, after dropping trailing EOS/stop tokens."""
    ids = list(generated)
    while ids and ids[-1] in eos_ids:
        ids.pop()
    if len(ids) < dim:
        raise ValueError(f"need {dim} action tokens, got {len(ids)} ids: {ids}")
    return ids[-dim:]


@dataclass(frozen=True)
class ActionStats:
    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray

    @classmethod
    def from_dict(cls, action: dict) -> "ActionStats":
        """From a statistics file's `action` entry (`{"q01", "q99", "mask", ...}`); without a
        mask, every dimension but the last (the gripper) is normalised."""
        q01, q99 = np.asarray(action["q01"], float), np.asarray(action["q99"], float)
        mask = np.asarray(action.get("mask", [True] * (len(q01) - 1) + [False]), bool)
        return cls(q01, q99, mask)

    def normalize(self, action: np.ndarray) -> np.ndarray:
        """The inverse of `unnormalize`, clipped to the bins' [-1, 1] range (float32)."""
        a = np.asarray(action, dtype=np.float64)
        scaled = np.clip(2 * (a - self.q01) / np.maximum(self.q99 - self.q01, 1e-8) - 1, -1, 1)
        return np.where(self.mask, scaled, a).astype(np.float32)

    def unnormalize(self, normalized: np.ndarray) -> np.ndarray:
        a = np.asarray(normalized, dtype=np.float64)
        scaled = 0.5 * (a + 1.0) * (self.q99 - self.q01) + self.q01
        return np.where(self.mask, scaled, a)


def load_stats(path: str | Path, unnorm_key: str = "") -> ActionStats:
    """The `action` statistics of `unnorm_key` in an OpenVLA dataset_statistics.json
    (`{key: {"action": {"q01", "q99", "mask", ...}}}`); with one key, `unnorm_key` may be empty."""
    data = json.loads(Path(path).read_text())
    if not unnorm_key:
        if len(data) != 1:
            raise ValueError(f"{path}: several datasets {sorted(data)}; set policy.unnorm_key")
        unnorm_key = next(iter(data))
    if unnorm_key not in data:
        raise ValueError(f"{path}: no unnorm_key {unnorm_key!r}; choose one of {sorted(data)}")
    return ActionStats.from_dict(data[unnorm_key]["action"])


def as_delta7(delta) -> tuple[float, ...]:
    """`delta` as the 7 floats an action is (dx, dy, dz, rx, ry, rz, gripper); ValueError for
    any other length."""
    d = tuple(float(x) for x in delta)
    if len(d) != 7:
        raise ValueError(f"an action is 7 values (dx, dy, dz, rx, ry, rz, gripper); got {len(d)}")
    return d


def gripper_to_open01(value: float) -> float:
    """OpenVLA's gripper is 1 = open after un-normalisation (Bridge: [0, 1] from the bins'
    [-1, 1] range mapped by the data); clip to [0, 1] for the Action message."""
    return float(np.clip(value, 0.0, 1.0))
