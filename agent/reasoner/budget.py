"""Forced step lengths: ECoT's real per-step token counts, for random-weight models.

A random model's text is garbage and its tags come at random places, so its latency would say
nothing about real traces. With a `Budget`, every step generates exactly `length(tag, t)` tokens
(stop ids off) and the scheduler then writes the next tag itself. Lengths are drawn per
(control step, tag) from a seeded uniform over ECoT's observed range (Fast ECoT Fig. 2b, Bridge V2
with the Llama-2 tokenizer: object grounding can exceed 120 tokens, gripper commands stay under
20), so every mode sees the same lengths at the same control step.
High-level steps keep their length across an episode, as their text does.
"""

from __future__ import annotations

import random
import zlib
from dataclasses import dataclass, field

from . import ecot

# tag -> (min, max) generated tokens per step; ACTION is 7 action ids + EOS.
ECOT_STEP_TOKENS: dict[str, tuple[int, int]] = {
    ecot.TASK: (8, 16),
    ecot.PLAN: (24, 48),
    ecot.VISIBLE: (40, 130),
    ecot.SUBTASK_REASONING: (18, 40),
    ecot.SUBTASK: (6, 14),
    ecot.MOVE_REASONING: (16, 36),
    ecot.MOVE: (4, 10),
    ecot.GRIPPER: (12, 20),
    ecot.ACTION: (8, 8),
}

# Natural (unforced) caps per step, generous; a trained model stops at the next tag.
NATURAL_CAP_TOKENS: dict[str, int] = {tag: 2 * hi + 16 for tag, (_, hi) in ECOT_STEP_TOKENS.items()}
NATURAL_CAP_TOKENS[ecot.ACTION] = 8


@dataclass(frozen=True)
class Budget:
    seed: int = 0
    ranges: dict[str, tuple[int, int]] = field(default_factory=lambda: dict(ECOT_STEP_TOKENS))

    def length(self, tag: str, t: int) -> int:
        """High-level steps keep one length per episode (their text rarely changes, paper
        Fig. 2a); low-level steps draw a new length every control step."""
        lo, hi = self.ranges[tag]
        t = -1 if tag in ecot.HIGH_LEVEL else t
        return random.Random(zlib.crc32(f"{self.seed}:{t}:{tag}".encode())).randint(lo, hi)

    def mean_trace_tokens(self) -> float:
        return sum((lo + hi) / 2 for lo, hi in self.ranges.values())
