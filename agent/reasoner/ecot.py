"""The ECoT trace: prompt template, tags, formatting and parsing by tag (never by position).

    TASK: ... PLAN: ... VISIBLE OBJECTS: ... SUBTASK REASONING: ... SUBTASK: ... MOVE REASONING: ...
    MOVE: ... GRIPPER POSITION: ... ACTION: <7 action tokens>

Bridge checkpoints use `BRIDGE_ORDER`; LIBERO checkpoints put VISIBLE OBJECTS after GRIPPER
POSITION (`LIBERO_ORDER`); a twin checkpoint may write GRIPPER POSITION right after VISIBLE
OBJECTS (`GRIPPER_FIRST_ORDER`), its config.json's "order" names which. Boxes are
`name [x1, y1, x2, y2]` in 256x256 pixels; the gripper position is 5 future (x, y) points as a
flat list of 10 integers.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

PROMPT_TEMPLATE = (
    "A chat between a curious user and an artificial intelligence assistant. The assistant gives "
    "helpful, detailed, and polite answers to the user's questions. USER: What action should the "
    "robot take to {instruction}? ASSISTANT:"
)

TASK, PLAN, VISIBLE, SUBTASK_REASONING, SUBTASK = (
    "TASK:", "PLAN:", "VISIBLE OBJECTS:", "SUBTASK REASONING:", "SUBTASK:")
MOVE_REASONING, MOVE, GRIPPER, ACTION = "MOVE REASONING:", "MOVE:", "GRIPPER POSITION:", "ACTION:"

TAGS: tuple[str, ...] = (TASK, PLAN, VISIBLE, SUBTASK_REASONING, SUBTASK, MOVE_REASONING, MOVE,
                         GRIPPER, ACTION)
BRIDGE_ORDER: tuple[str, ...] = TAGS
LIBERO_ORDER: tuple[str, ...] = (TASK, PLAN, SUBTASK_REASONING, SUBTASK, MOVE_REASONING, MOVE,
                                 GRIPPER, VISIBLE, ACTION)
# The gripper's points before the reasoning about where to move: MOVE REASONING's side of the
# target is then a comparison of the target's box with the gripper's first point, both already
# written (session 18: a model that writes the points after MOVE learned a height shortcut).
GRIPPER_FIRST_ORDER: tuple[str, ...] = (TASK, PLAN, VISIBLE, GRIPPER, SUBTASK_REASONING, SUBTASK,
                                        MOVE_REASONING, MOVE, ACTION)
ORDERS: dict[str, tuple[str, ...]] = {"bridge": BRIDGE_ORDER, "libero": LIBERO_ORDER,
                                      "gripper-first": GRIPPER_FIRST_ORDER}
# MOVE REASONING's sides of the target from the gripper, per base-frame axis x, y, z:
# (the negative side's words, the positive side's).
RELATION_PAIRS: tuple[tuple[str, str], ...] = (("behind", "in front of"),
                                               ("to the right of", "to the left of"),
                                               ("below", "above"))
# Slow-changing steps (the paper's high-level reasoning); the rest are refreshed every step.
HIGH_LEVEL: frozenset[str] = frozenset({TASK, PLAN, SUBTASK_REASONING, SUBTASK})

# Longest tags first, so that "SUBTASK REASONING:" is not read as "SUBTASK:" or "TASK:".
_TAG_RE = re.compile("|".join(re.escape(t) for t in sorted(TAGS, key=len, reverse=True)))


def relation_words(text: str) -> tuple[str | None, ...]:
    """Per axis of `RELATION_PAIRS`, the side a MOVE REASONING text names (None: neither)."""
    out = []
    for neg, pos in RELATION_PAIRS:
        has_neg, has_pos = neg in text, pos in text
        out.append(None if has_neg == has_pos else neg if has_neg else pos)
    return tuple(out)


def relation_phrase(sides) -> str:
    """MOVE REASONING's relation for one side per axis of `RELATION_PAIRS` (-1: the negative
    side's words, +1: the positive's, 0: neither): "in front of, to the left of and below";
    "at" when no side is named (sim_twin/annotate.py labels with it, the relation head writes
    with it)."""
    words = [pair[1] if s > 0 else pair[0] for s, pair in zip(sides, RELATION_PAIRS) if s]
    if not words:
        return "at"
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def same_sides(said: str, meant: str) -> tuple[bool | None, ...]:
    """Per axis of `RELATION_PAIRS`: whether MOVE REASONING text `said` names the side that
    `meant` names (None where `meant` names neither)."""
    return tuple(None if m is None else s == m
                 for s, m in zip(relation_words(said), relation_words(meant)))


def prompt_text(instruction: str) -> str:
    """The ECoT prompt up to `ASSISTANT:`; the first tag (`TASK:`) follows it."""
    return PROMPT_TEMPLATE.format(instruction=instruction.strip().rstrip("?.!").lower())


@dataclass(frozen=True)
class Trace:
    """One step's reasoning: text per tag, in the order generated (ACTION text excluded)."""
    steps: tuple[tuple[str, str], ...] = ()

    def get(self, tag: str, default: str = "") -> str:
        return next((text for t, text in self.steps if t == tag), default)

    @property
    def tags(self) -> tuple[str, ...]:
        return tuple(t for t, _ in self.steps)

    def text(self) -> str:
        return format_trace(self.steps)


def format_trace(steps) -> str:
    """`TAG text TAG text ...`, one space between parts."""
    return " ".join(f"{tag} {text}".strip() for tag, text in steps)


def parse_trace(text: str) -> Trace:
    """Splits `text` at every tag, wherever the tags are and in whatever order."""
    matches = list(_TAG_RE.finditer(text))
    steps = []
    for m, nxt in zip(matches, matches[1:] + [None]):
        end = nxt.start() if nxt is not None else len(text)
        steps.append((m.group(0), text[m.end():end].strip()))
    return Trace(tuple(steps))


_BOX_RE = re.compile(r"([^\[\],]+?)\s*\[\s*(\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*\]")


def parse_boxes(text: str) -> list[tuple[str, tuple[int, int, int, int]]]:
    """VISIBLE OBJECTS text -> [(name, (x1, y1, x2, y2))], pixels of the 256x256 image."""
    return [(m.group(1).strip(" ,"), tuple(int(m.group(i)) for i in range(2, 6)))
            for m in _BOX_RE.finditer(text)]


def parse_gripper(text: str) -> list[tuple[int, int]]:
    """GRIPPER POSITION text -> up to 5 future (x, y) points; [] if it is not a list of ints."""
    nums = [int(n) for n in re.findall(r"-?\d+", text)]
    return list(zip(nums[0::2], nums[1::2]))


@dataclass
class StepStats:
    """What one reasoning step cost: for the Trace message."""
    tag: str
    text: str = ""
    tokens_generated: int = 0
    tokens_processed: int = 0
    ms: float = 0.0
    cache_hit_tokens: int = 0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = {"tag": self.tag, "text": self.text, "tokens_generated": self.tokens_generated,
             "tokens_processed": self.tokens_processed, "ms": round(self.ms, 3),
             "cache_hit_tokens": self.cache_hit_tokens}
        d.update(self.extra)
        return d
