"""Fast ECoT with the low-level tail decoded on the current frame: `fast-tail`, `fast-async-tail`.

Under `fast` and `fast-async` every reasoning step reads the previous frame's trace, so MOVE
REASONING and MOVE, which the action follows (twin-v3: on 0.99 of its `ecot` steps), describe the
frame before. These modes split the order after its last high-level step (ecot.HIGH_LEVEL): the
head (TASK, PLAN, SUBTASK and the steps between them: slow to change, partly written by the
heads) is reused and refreshed as Fast ECoT does, and the tail (the gripper-first order's MOVE
REASONING, MOVE; Bridge's MOVE REASONING, MOVE, GRIPPER) is decoded in order on the current
frame, on the head, before the action: ~20 tokens more than the action alone.

`fast-tail`: the head's requests (each on the previous trace, as `fast`'s) run beside the tail's
chain and the action; the step ends when all are back, and the next step reads the new head.
`fast-async-tail`: the tail and the action are priority requests, awaited; the head is refreshed
in the background on the current frame, one refresh at most in flight (`fast-async`'s refresh).
"""

from __future__ import annotations

from .. import ecot
from .base import Ctx, Scheduler, Steps
from .fast import FastAsync, fan_out, gathered
from .sequential import run_action, run_steps


def split_order(order) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(head, tail): the tail is the steps after the last high-level one (all of them if the
    order has none)."""
    order = tuple(order)
    last = max((i for i, t in enumerate(order) if t in ecot.HIGH_LEVEL), default=-1)
    return order[:last + 1], order[last + 1:]


class FastTail(Scheduler):
    name = "fast-tail"

    def __init__(self, engine, budget=None):
        super().__init__(engine, budget)
        self.head, self.tail = split_order(self.order)
        self._prev: Steps = []  # the last step's head

    def _forget(self) -> None:
        self._prev = []

    def _step(self, ctx: Ctx):
        stats: list = []
        if not self._prev:  # first step of an episode: the sequential trace
            steps = run_steps(ctx, self.order, [], stats)
            self._prev = [(t, c) for t, c in steps if t in self.head]
            return run_action(ctx, steps, stats), steps, stats, {}
        ctx.write_stage(self._prev)
        asked = [t for t in self.head if t not in ctx.written]
        futs = fan_out(ctx, self._prev, asked)  # the head's refresh, beside the tail
        tail_stats: list = []
        steps = run_steps(ctx, self.tail, ctx.with_written(self._prev), tail_stats)
        action = run_action(ctx, steps, tail_stats)
        got = dict(zip(asked, (f.result() for f in futs)))  # synchronise
        self._prev = gathered(ctx, self.head, got, stats)
        # The trace is the one the action read: the head it was given and this frame's tail.
        return action, steps, stats + tail_stats, {}


class FastAsyncTail(FastAsync):
    name = "fast-async-tail"

    def __init__(self, engine, budget=None):
        super().__init__(engine, budget, action_first=True)
        self.head, self.tail = split_order(self.order)
        self.refreshed = self.head

    def _step(self, ctx: Ctx):
        stats: list = []
        cache, epoch, idle, patient = self._state(ctx)
        if not cache:  # first step of an episode: the sequential trace fills the head's cache
            return self._bootstrap(ctx, stats)
        # The tail and the action first (the refresh's rows wait, unless it has waited too
        # long), then the head's refresh on this frame: its prompts are prefixes of theirs.
        steps = run_steps(ctx, self.tail, ctx.with_written(cache), stats, priority=patient)
        action = run_action(ctx, steps, stats, priority=patient)
        self._refresh(ctx, cache, epoch, idle)
        return action, steps, stats, {"refreshing": True, "refresh_started": idle}
