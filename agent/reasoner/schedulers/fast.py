"""Fast ECoT (Algorithms 1 and 2 of the paper).

`fast`: N+1 concurrent requests; request i = prefix + previous trace up to tag i, then tag i;
each stops at the next tag; one synchronisation; the new trace is the N answers, the action the
last. The first step of an episode (no previous trace) runs the sequential trace.

`fast-async`: the action request (cached reasoning R^c + ~8 tokens) is awaited alone; the N
reasoning requests run in the background on the same engine and each updates R^c under a lock
when it finishes. At most one refresh is in flight, so requests never pile up. The action is a
priority request: the batched engine decodes it alone, the refresh's rows waiting, so the
refresh advances between control steps (at 5 Hz most of each period) and does not slow the
action; a refresh in flight for over REFRESH_PATIENCE_S shares the steps again (never starved).
"""

from __future__ import annotations

import threading
import time

from .. import ecot
from ..engines.base import GenRequest
from .base import Ctx, Scheduler, Steps, action_of
from .sequential import run_action, run_steps


def fan_out(ctx: Ctx, prev: Steps, tags, priority: bool = False) -> list:
    """Submits one request per tag (each conditioned on `prev` up to it); returns the futures."""
    return ctx.s.engine.submit([ctx.request(ctx.ids_upto(prev + [(ecot.ACTION, [])], tag), tag,
                                            priority) for tag in tags])


def gathered(ctx: Ctx, tags, got: dict, stats: list) -> Steps:
    """The steps of `tags` from the answers `got` ({tag: GenResult}), the heads' written steps
    of this frame in place; each step's stats appended to `stats`."""
    steps: Steps = []
    for tag in tags:
        if tag in ctx.written:
            steps.append((tag, ctx.written[tag]))
            stats.append(ctx.written_stats(tag))
            continue
        content = ctx.content(got[tag], tag)
        steps.append((tag, content))
        stats.append(ctx.stats(tag, got[tag], content))
    return steps


def warm_prefix(ctx: Ctx, prev: Steps) -> None:
    """Prefills the ACTION prompt, of which every other request's prompt is a prefix, so that
    the N+1 requests hit its cached blocks instead of each prefilling the shared context
    (measured on CPU: ~2,300 -> ~600 prompt tokens per step)."""
    ids = ctx.ids_upto(prev + [(ecot.ACTION, [])], ecot.ACTION)
    # Two tokens: a request that ends with its prefill never marks its blocks shareable.
    ctx.s.engine.generate([GenRequest(tuple(ids), 2, (), "prefill")])


class Fast(Scheduler):
    name = "fast"

    def __init__(self, engine, budget=None, warm: bool = True):
        super().__init__(engine, budget)
        self.warm = warm
        self._prev: Steps = []

    def _forget(self) -> None:
        self._prev = []

    def _step(self, ctx: Ctx):
        stats: list = []
        if not self._prev:
            steps = run_steps(ctx, self.order, [], stats)
            action = run_action(ctx, steps, stats)
        else:  # the layout and stage heads' steps (ctx.written) need no request
            ctx.write_stage(self._prev)
            asked = [t for t in self.order if t not in ctx.written]
            tags = asked + [ecot.ACTION]
            if self.warm and ctx.s.engine.admits_in_order:
                # The ACTION prompt, of which every other is a prefix, admitted first warms the
                # cache for the rest of the same submission.
                futs = fan_out(ctx, self._prev, tags[-1:] + tags[:-1])
                futs = futs[1:] + futs[:1]
            else:
                if self.warm:
                    warm_prefix(ctx, self._prev)
                futs = fan_out(ctx, self._prev, tags)
            results = [f.result() for f in futs]  # synchronise
            steps = gathered(ctx, self.order, dict(zip(asked, results)), stats)
            stats.append(ctx.stats(ecot.ACTION, results[-1], results[-1].ids))
            action = action_of(self.policy, results[-1].ids)
        self._prev = steps
        return action, steps, stats, {}


# A refresh in flight longer than this stops yielding to the action (the action's rows then
# share the engine's steps with it): steps that come back to back, with no idle time between
# them, would otherwise starve it and the action would read one trace for ever. At 5 Hz a
# refresh takes 0.5-0.8 s on 2 cores.
REFRESH_PATIENCE_S = 1.0


class FastAsync(Scheduler):
    name = "fast-async"

    def __init__(self, engine, budget=None, action_first: bool = True):
        super().__init__(engine, budget)
        # Submit the reasoning refresh right after the action returns (its prompts then hit the
        # action prompt's cached blocks) rather than together with it (Algorithm 2 as written).
        self.action_first = action_first
        self.refreshed = self.order  # the tags a refresh asks for (but the heads' written ones)
        self._lock = threading.Lock()
        self._cache: Steps = []
        self._inflight = 0
        self._epoch = 0
        self._refresh_t0 = 0.0
        self.refreshes = 0

    def _forget(self) -> None:
        with self._lock:
            self._cache, self._epoch = [], self._epoch + 1

    def _update(self, tag: str, ctx: Ctx, epoch: int, fut) -> None:
        content = ctx.content(fut.result(), tag) if fut.exception() is None else None
        with self._lock:
            i = next((k for k, (t, _) in enumerate(self._cache) if t == tag), None)
            if epoch == self._epoch and content is not None and i is not None:
                self._cache[i] = (tag, content)
            self._inflight -= 1
            if self._inflight == 0:
                self.refreshes += 1

    def _refresh(self, ctx: Ctx, cache: Steps, epoch: int, idle: bool) -> None:
        """Starts the N reasoning requests on this frame unless a refresh is in flight."""
        if not idle:
            return
        tags = [t for t in self.refreshed if t not in ctx.written]  # the heads' need no request
        with self._lock:
            self._inflight, self._refresh_t0 = len(tags), time.monotonic()
            if epoch == self._epoch:
                self._cache = ctx.with_written(self._cache)
        for tag, fut in zip(tags, fan_out(ctx, cache, tags)):
            fut.add_done_callback(lambda f, tag=tag: self._update(tag, ctx, epoch, f))

    def _state(self, ctx: Ctx) -> tuple[Steps, int, bool, bool]:
        """(cache, epoch, idle, patient): R^c as now, no refresh in flight, the action may be
        a priority request; the stage (with a stage head) written from the cache."""
        with self._lock:
            cache, epoch, idle = list(self._cache), self._epoch, self._inflight == 0
            patient = idle or time.monotonic() - self._refresh_t0 < REFRESH_PATIENCE_S
        ctx.write_stage(cache)
        return cache, epoch, idle, patient

    def _bootstrap(self, ctx: Ctx, stats: list):
        """An episode's first step (no cache): the sequential trace, which fills R^c."""
        steps = run_steps(ctx, self.order, [], stats)
        with self._lock:
            self._cache = [(t, c) for t, c in steps if t in self.refreshed]
        return run_action(ctx, steps, stats), steps, stats, {"refreshing": False}

    def _step(self, ctx: Ctx):
        stats: list = []
        cache, epoch, idle, patient = self._state(ctx)
        if not cache:
            return self._bootstrap(ctx, stats)
        # The action first: the refresh's rows wait while it decodes (on the batched engine),
        # unless the refresh has waited too long already.
        action_fut = fan_out(ctx, cache, [ecot.ACTION], priority=patient)[0]
        if not self.action_first:
            self._refresh(ctx, cache, epoch, idle)
        res = action_fut.result()  # wait for the action only
        if self.action_first:  # the reasoning prompts are prefixes of the action's: cache hits
            self._refresh(ctx, cache, epoch, idle)
        stats.append(ctx.stats(ecot.ACTION, res, res.ids))
        return action_of(self.policy, res.ids), ctx.with_written(cache), stats, {"refreshing": True,
                                                                "refresh_started": idle}

    def drain(self, timeout_s: float = 30.0) -> None:
        """Waits for the background refresh (tests, benchmarks, shutdown)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                if self._inflight == 0:
                    return
            time.sleep(0.005)

    def close(self) -> None:
        self.drain()
