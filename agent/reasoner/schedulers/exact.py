"""`fast-exact`: the previous trace as a draft that the model verifies (prompt-lookup
speculative decoding), so the trace is token for token what `ecot` produces under greedy decoding.

Per tag, the draft is the previous step's content for that tag; after a rejection the draft
re-aligns by prompt lookup: the longest recent n-gram of the new text found in the old content,
else in this trace so far (repeated names, numbers, phrases), else the old content by position. Each verification is one forward over pending + draft; accepted
tokens cost no extra forward, so a stable trace costs a handful of forwards instead of one per
token. The ends of steps follow `ecot` exactly: a budgeted step ends after its length, a natural
one at the first stop id; then the scheduled tag is written.
"""

from __future__ import annotations

from .. import ecot
from ..ecot import StepStats
from .base import Ctx, Scheduler, Steps, action_of

DRAFT_TOKENS = 48   # longest draft per verification
LOOKUP_NGRAM = 3    # n-gram length used to re-align a draft after a rejection


def _lookup(tail: list[int], source: list[int], max_len: int) -> list[int]:
    """What follows the last occurrence of `tail` in `source` ([] if none)."""
    n = len(tail)
    for j in range(len(source) - n - 1, -1, -1):
        if source[j:j + n] == tail:
            return source[j + n:j + n + max_len]
    return []


def propose(out: list[int], prev: list[int], max_len: int, history: list[int] = ()) -> list[int]:
    """A draft to follow `out`: n-gram lookup in `prev` (this tag last step), then in `history`
    (this trace so far, `out` included), then `prev` by position."""
    for n in range(min(LOOKUP_NGRAM, len(out)), 1, -1):
        for source in (prev, list(history)):
            draft = _lookup(out[-n:], source, max_len)
            if draft:
                return draft
    return prev[len(out):len(out) + max_len]


class FastExact(Scheduler):
    name = "fast-exact"

    def __init__(self, engine, budget=None, draft_tokens: int = DRAFT_TOKENS):
        super().__init__(engine, budget)
        self.draft_tokens = draft_tokens
        self._prev: dict[str, list[int]] = {}

    def _forget(self) -> None:
        self._prev = {}

    def _limit(self, ctx: Ctx, tag: str) -> tuple[int, tuple[int, ...]]:
        req = ctx.request([], tag)
        return req.max_new_tokens, req.stop_ids

    def _gen_step(self, session, ctx: Ctx, tag: str, history: list[int],
                  skip: int = 0) -> tuple[list[int], int, int]:
        """One tag's content, the cache left right after it; (content, forwards, accepted).
        `skip`: the previous content's first tokens that this step was given (an opening)."""
        limit, stops = self._limit(ctx, tag)
        prev, out, forwards, accepted = self._prev.get(tag, [])[skip:], [], 0, 0
        k = self.draft_tokens  # adaptive: full after a full accept, short after a rejection
        while True:
            room = min(limit - len(out) - 1, k)
            # The pending greedy token comes first; the draft is what follows it in `prev`.
            head = out + [session.pending]
            draft = propose(head, prev, room, history + head) if room > 0 else []
            emitted = session.advance(draft)
            k = self.draft_tokens if len(emitted) - 1 == len(draft) else len(emitted)
            forwards, accepted = forwards + 1, accepted + len(emitted) - 1
            for j, tok in enumerate(emitted):
                if tok in stops and tag != ecot.ACTION:  # the stop id is not content
                    session.rollback(len(emitted) - j)
                    return out, forwards, accepted
                out.append(tok)
                if tok in stops or len(out) >= limit:
                    session.rollback(len(emitted) - j - 1)
                    return out, forwards, accepted

    def _step(self, ctx: Ctx):
        stats: list[StepStats] = []
        steps: Steps = []
        session = self.engine.greedy_session(ctx.prefix + ctx.tag_ids(self.order[0]))
        tags = list(self.order) + [ecot.ACTION]
        for k, tag in enumerate(tags):
            n0, t0 = self.engine.tokens_processed(), _now()
            history = [i for _, c in steps for i in c]
            ctx.write_stage(steps)
            if tag in ctx.written:  # the layout or stage heads wrote it: forced, nothing generated
                session.force(ctx.written[tag] + ctx.tag_ids(tags[k + 1]))
                steps.append((tag, ctx.written[tag]))
                stats.append(ctx.written_stats(tag))
                continue
            opening = ctx.opening_for(tag, steps)
            if opening:
                session.force(opening)
            out, forwards, accepted = self._gen_step(session, ctx, tag, history, len(opening))
            out = opening + out
            if k + 1 < len(tags):
                session.force(ctx.tag_ids(tags[k + 1]))
                steps.append((tag, out))
            stats.append(StepStats(tag, "" if tag == ecot.ACTION else self.policy.decode(out),
                                   tokens_generated=len(out) - len(opening),
                                   tokens_processed=self.engine.tokens_processed() - n0,
                                   ms=(_now() - t0) / 1e6, cache_hit_tokens=0,
                                   extra={"forwards": forwards, "draft_accepted": accepted}))
        self._prev = dict(steps)
        self._prev[ecot.ACTION] = out
        accepted = sum(s.extra.get("draft_accepted", 0) for s in stats)
        return action_of(self.policy, out), steps, stats, {
            "forwards": sum(s.extra.get("forwards", 0) for s in stats),
            "draft_accept_rate": accepted / max(1, sum(s.tokens_generated for s in stats))}


def _now() -> int:
    import time
    return time.monotonic_ns()
