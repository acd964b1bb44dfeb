"""The ECoT baselines: the whole trace step after step (`ecot`), high-level steps every k control
steps (`ecot-5step`), high-level steps refreshed in the background (`ecot-async`), and `ecot` on
an int8 model (`ecot-quant`).

A step is one request that stops at the next tag; the next request extends it, so the engine's
prefix cache serves everything but the newest block: the cost is the sequential ECoT decode.
"""

from __future__ import annotations

import threading

from .. import ecot
from .base import Ctx, Scheduler, Steps, action_of


def run_steps(ctx: Ctx, tags, steps: Steps, stats: list, keep: dict | None = None,
              priority: bool = False) -> Steps:
    """Generates `tags` in order after `steps`; a tag in `keep` reuses that content instead.
    `priority` requests go before others on the batched engine (GenRequest.priority)."""
    steps = list(steps)
    for tag in tags:
        ctx.write_stage(steps)
        if tag in ctx.written:  # the layout (or stage) heads wrote it for this frame
            steps.append((tag, ctx.written[tag]))
            stats.append(ctx.written_stats(tag))
            continue
        if keep is not None and tag in keep:
            steps.append((tag, keep[tag]))
            continue
        res = ctx.s.engine.generate([ctx.request(ctx.ids_upto(steps, tag), tag, priority)])[0]
        content = ctx.content(res, tag)
        steps.append((tag, content))
        stats.append(ctx.stats(tag, res, content))
    return steps


def run_action(ctx: Ctx, steps: Steps, stats: list, priority: bool = False) -> list[int]:
    ids = ctx.ids_upto(steps + [(ecot.ACTION, [])], ecot.ACTION)
    res = ctx.s.engine.generate([ctx.request(ids, ecot.ACTION, priority)])[0]
    stats.append(ctx.stats(ecot.ACTION, res, res.ids))
    return action_of(ctx.policy, res.ids)


class Ecot(Scheduler):
    """The baseline: every step, the whole trace, sequentially."""
    name = "ecot"

    def _step(self, ctx: Ctx):
        stats: list = []
        steps = run_steps(ctx, self.order, [], stats)
        return run_action(ctx, steps, stats), steps, stats, {}


class EcotQuant(Ecot):
    """`ecot` on a quantised model (int8 dynamic on CPU, bitsandbytes 8-bit on GPU)."""
    name = "ecot-quant"
    quantize = "int8"


class EcotEveryK(Scheduler):
    """High-level steps regenerated every `k` control steps, low-level steps every step."""
    name = "ecot-5step"

    def __init__(self, engine, budget=None, k: int = 5):
        super().__init__(engine, budget)
        self.k = k
        self._high: dict[str, list[int]] = {}
        self._count = 0

    def _forget(self) -> None:
        self._high, self._count = {}, 0

    def _step(self, ctx: Ctx):
        stats: list = []
        keep = self._high if (self._high and self._count % self.k) else None
        steps = run_steps(ctx, self.order, [], stats, keep)
        self._high = {t: c for t, c in steps if t in ecot.HIGH_LEVEL}
        self._count += 1
        return run_action(ctx, steps, stats), steps, stats, {"high_level_fresh": keep is None}


class EcotAsync(Scheduler):
    """High-level steps refreshed by a background thread (sequential, on the newest frame);
    low-level steps and the action in the foreground on the cached high-level steps."""
    name = "ecot-async"

    def __init__(self, engine, budget=None):
        super().__init__(engine, budget)
        self._lock = threading.Lock()
        self._high: dict[str, list[int]] = {}
        self._worker: threading.Thread | None = None
        self._epoch = 0

    def _forget(self) -> None:
        with self._lock:
            self._high, self._epoch = {}, self._epoch + 1

    def _refresh(self, ctx: Ctx, epoch: int) -> None:
        high = [t for t in self.order if t in ecot.HIGH_LEVEL]
        steps: Steps = []
        for tag in high:  # the high-level steps in order, each on the ones before it
            steps = run_steps(ctx, [tag], steps, [])
        with self._lock:
            if epoch == self._epoch:
                self._high = dict(steps)

    def _step(self, ctx: Ctx):
        stats: list = []
        with self._lock:
            high = dict(self._high)
            epoch = self._epoch
        if not high:  # first step of an episode: the whole trace, then cache its high level
            steps = run_steps(ctx, self.order, [], stats)
            with self._lock:
                self._high = {t: c for t, c in steps if t in ecot.HIGH_LEVEL}
        else:
            if self._worker is None or not self._worker.is_alive():
                self._worker = threading.Thread(target=self._refresh, args=(ctx, epoch),
                                                name="ecot-async-refresh", daemon=True)
                self._worker.start()
            steps = run_steps(ctx, self.order, [], stats, keep=high)
        return run_action(ctx, steps, stats), steps, stats, {}

    def close(self) -> None:
        if self._worker is not None:
            self._worker.join(timeout=30)
