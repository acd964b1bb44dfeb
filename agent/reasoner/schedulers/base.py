"""The scheduler seam: `step(obs) -> Decision` over one engine; `reset()` forgets cached reasoning.

Traces are kept as token ids per tag, never re-tokenised: request i of a step is
`prefix + tag_1 r_1 ... tag_{i-1} r_{i-1} + tag_i`, which is a prefix of every later request, so
the engine's prefix cache serves the shared part.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from .. import ecot
from ..actions import ACTION_DIM
from ..budget import NATURAL_CAP_TOKENS, Budget
from ..ecot import StepStats
from ..engines.base import GenRequest, GenResult
from ..layoutmemory import LayoutMemory
from ..stagehold import StageHold

Steps = list[tuple[str, list[int]]]  # [(tag, content ids)], reasoning tags only


@dataclass(frozen=True)
class Observation:
    rgb224: np.ndarray   # 224x224x3 uint8
    instruction: str
    t: int               # control step index within the episode (budget lengths key on it)
    # The arm's state for a policy that takes it (PolicyModel.proprio_dims; twin.PROPRIO_NAMES:
    # TCP x, y, z m, hand opening 0..1); None for one that does not.
    proprio: tuple[float, ...] | None = None


@dataclass
class Decision:
    action_ids: list[int]
    steps: Steps
    stats: list[StepStats]
    latency_ms: float
    tokens_generated: int
    tokens_processed: int
    extra: dict = field(default_factory=dict)

    @property
    def cache_hit_tokens(self) -> int:
        return sum(s.cache_hit_tokens for s in self.stats)


class Scheduler(ABC):
    name: str = ""
    quantize: str = ""  # the model this mode needs: "" or "int8"

    def __init__(self, engine, budget: Budget | None = None):
        self.engine, self.policy, self.budget = engine, engine.policy, budget
        self.order = tuple(t for t in self.policy.order if t != ecot.ACTION)
        # The stage head's step across frames (stagehold.py); no hold unless the run config
        # asks for one (`policy.stage_confirm_steps`, set by build_reasoner).
        self.stage_hold = StageHold()
        # The layout heads' objects across frames (layoutmemory.py); off unless the run config
        # asks for it (`policy.layout_memory_frames`, set by build_reasoner).
        self.layout_memory = LayoutMemory()

    @abstractmethod
    def _step(self, ctx: "Ctx") -> tuple[list[int], Steps, list[StepStats], dict]:
        ...

    def step(self, obs: Observation) -> Decision:
        t0, n0 = time.monotonic_ns(), self.engine.tokens_processed()
        ctx = Ctx(self, obs)
        action_ids, steps, stats, extra = self._step(ctx)
        return Decision(action_ids, steps, stats, (time.monotonic_ns() - t0) / 1e6,
                        sum(s.tokens_generated for s in stats),
                        self.engine.tokens_processed() - n0, extra)

    def reset(self) -> None:
        """A new episode or instruction: forget cached reasoning, the held stage and the
        remembered objects."""
        self.stage_hold.reset()
        self.layout_memory.reset()
        self._forget()

    def _forget(self) -> None:
        """A mode's own cached reasoning, forgotten at `reset`."""

    def close(self) -> None:
        ...


class Ctx:
    """One control step's prompt material: the frame's prefix and the request builders."""

    def __init__(self, sched: Scheduler, obs: Observation):
        self.s, self.obs, self.policy = sched, obs, sched.policy
        image_ids = self.policy.encode_image(obs.rgb224, obs.proprio)
        self.prefix = self.policy.prefix_ids(obs.instruction, image_ids)
        # The layout heads' steps for this frame (a checkpoint with heads, models/heads.py):
        # `written` steps take no request and replace any cached content in every prompt;
        # an `opening` starts its step's request, the decoder going on from it.
        # With the layout memory on, an object hidden this frame is listed where it was seen.
        read = self.policy.read_layout
        memory = sched.layout_memory
        self.layout = memory.update(read(obs.rgb224)) if read is not None else None
        self.written, self.opening = self.policy.written_steps(obs.rgb224, self.layout)
        self.written_by = {tag: "heads" for tag in self.written}
        if read is not None and memory.last_kept and ecot.VISIBLE in self.written_by:
            self.written_by[ecot.VISIBLE] = "heads, memory"
        self._openings: dict[str, list[int]] = {}  # each tag's opening as last asked for
        self._staged = False
        # ecot-async's background refresh runs its steps on the same frame's Ctx: the stage
        # is written once per frame (the episode's StageHold counts frames) whichever comes first.
        self._stage_lock = threading.Lock()

    def write_stage(self, steps: Steps) -> None:
        """With a stage head (models/stage.py): SUBTASK REASONING and SUBTASK become written
        steps of this frame once `steps` (this trace so far, or the cached one) hold a PLAN.
        Called before each step is asked for; the first PLAN seen decides."""
        if self.policy.stage is None:
            return
        plan = next((c for t, c in steps if t == ecot.PLAN), None)
        if plan is None:
            return
        with self._stage_lock:
            if self._staged:
                return
            self._staged = True
            hold = self.s.stage_hold
            for tag, ids in self.policy.stage_ids(self.layout, plan, self.obs.proprio,
                                                  hold).items():
                self.written[tag] = ids
                self.written_by[tag] = "stage head, held" if hold.last_held else "stage head"

    def opening_for(self, tag: str, steps: Steps) -> list[int]:
        """The opening of `tag`'s request when it follows `steps`: the heads' (`opening`), or
        for MOVE REASONING with a relation head (models/relation.py) the relation of the
        SUBTASK that the request's prompt holds (the stage head's for this frame, else the one
        in `steps`). `content` prepends the same to what is generated."""
        ids = self.opening.get(tag, [])
        if tag == ecot.MOVE_REASONING and self.policy.relate is not None:
            subtask = next((c for t, c in self.with_written(steps) if t == ecot.SUBTASK), None)
            if subtask is not None:
                ids = self.policy.relation_ids(self.layout, subtask, self.obs.proprio)
        self._openings[tag] = ids
        return ids

    def tag_ids(self, tag: str) -> list[int]:
        return list(self.policy.tag_ids[tag])

    def ids_upto(self, steps: Steps, tag: str) -> list[int]:
        """prefix + the steps before `tag` (in the checkpoint's order) + `tag`."""
        ids = list(self.prefix)
        for t, content in steps:
            if t == tag:
                break
            ids += self.tag_ids(t) + self.written.get(t, content)
        return ids + self.tag_ids(tag) + self.opening_for(tag, steps)

    def request(self, ids: list[int], tag: str, priority: bool = False) -> GenRequest:
        if self.s.budget is not None:  # forced length: exactly this many tokens
            return GenRequest(tuple(ids), self.s.budget.length(tag, self.obs.t), (), tag,
                              priority)
        stops = (self.policy.eos_id,) if tag == ecot.ACTION else self.policy.stop_ids()
        return GenRequest(tuple(ids), NATURAL_CAP_TOKENS[tag], stops, tag, priority)

    def content(self, result: GenResult, tag: str = "") -> list[int]:
        """The step's content ids: its opening (the heads' or the relation head's, as its
        request was built with) and what was generated, the stop id dropped."""
        ids = list(result.ids)
        if ids and self.s.budget is None and ids[-1] in self.policy.stop_ids():
            ids.pop()
        return self._openings.get(tag, self.opening.get(tag, [])) + ids

    def written_stats(self, tag: str) -> StepStats:
        """A step the layout or stage heads wrote: its text, nothing generated."""
        return StepStats(tag, self.policy.decode(self.written[tag]),
                         extra={"written_by": self.written_by[tag]})

    def with_written(self, steps: Steps) -> Steps:
        """`steps` with this frame's written steps in place of their cached content."""
        return [(t, self.written.get(t, c)) for t, c in steps]

    def stats(self, tag: str, result: GenResult, content: list[int]) -> StepStats:
        text = "" if tag == ecot.ACTION else self.policy.decode(content)
        return StepStats(tag, text, tokens_generated=len(result.ids),
                         tokens_processed=result.prompt_len - result.cached_tokens + len(result.ids),
                         ms=result.ms, cache_hit_tokens=result.cached_tokens)


def action_of(policy, ids: list[int]) -> list[int]:
    """The 7 action ids of an ACTION generation (EOS dropped first). A model that stops early
    (a random one, or a trained one in a context it never saw) has the missing dims filled
    with the bin of 0: no motion on them, where id 0 would decode to the -1 extreme."""
    from ..actions import action_ids_from_generated
    ids = list(ids)
    while ids and ids[-1] == policy.eos_id:
        ids.pop()
    neutral = int(policy.actions.encode(np.zeros(1))[0])
    ids += [neutral] * max(0, ACTION_DIM - len(ids))
    return action_ids_from_generated(ids, {policy.eos_id})


def steps_text(policy, steps: Steps) -> str:
    return ecot.format_trace([(t, policy.decode(c)) for t, c in steps])
