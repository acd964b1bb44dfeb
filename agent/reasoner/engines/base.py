"""The engine seam: submit token-id requests, get generated ids back.

    submit(requests) -> futures     concurrent; returns at once (continuous batching)
    generate(requests) -> results   submit + wait: one synchronisation
    greedy_session(prompt_ids)      a sequence the caller extends with drafts (fast-exact)
    tokens_processed()              tokens the decoder has run so far, padding included
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from concurrent.futures import Future
from dataclasses import dataclass, field


@dataclass(frozen=True)
class GenRequest:
    prompt_ids: tuple[int, ...]
    # Budget; with `stop_ids` empty the request generates exactly this many tokens (forced length).
    max_new_tokens: int
    # Generation ends after one of these ids (the id is included in the result).
    stop_ids: tuple[int, ...] = ()
    tag: str = ""
    # An engine that can (the batched one) decodes priority requests alone while any is live,
    # the others waiting: fast-async's action is not slowed by the refresh that shares the
    # engine. Outputs are the same either way; only the order of the work changes.
    priority: bool = False


@dataclass
class GenResult:
    ids: list[int]
    prompt_len: int
    cached_tokens: int = 0          # prompt tokens served from the prefix cache
    t_submit_ns: int = 0
    t_done_ns: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def ms(self) -> float:
        return (self.t_done_ns - self.t_submit_ns) / 1e6


class GreedySession(ABC):
    """One greedy sequence with a KV cache: `advance(draft)` verifies a draft in one forward."""

    @abstractmethod
    def advance(self, draft: list[int]) -> list[int]:
        """Emits the pending greedy token plus the accepted prefix of `draft`; returns them."""

    @abstractmethod
    def force(self, ids: list[int]) -> None:
        """Appends `ids` regardless of the model (a tag); the pending token is dropped."""

    @abstractmethod
    def rollback(self, n: int) -> None:
        """Drops the last `n` tokens of the sequence (the pending token becomes stale)."""

    @property
    @abstractmethod
    def pending(self) -> int:
        """The greedy next token after the sequence so far."""


class Engine(ABC):
    name: str = ""
    # True when requests of one `submit` are admitted in their order, each finding the prompts
    # admitted before it in the prefix cache (so the longest of a shared-prefix group, put
    # first, serves the others without a separate warming request).
    admits_in_order: bool = False

    def __init__(self, policy):
        self.policy = policy

    @abstractmethod
    def submit(self, requests: list[GenRequest]) -> list[Future]:
        ...

    def generate(self, requests: list[GenRequest]) -> list[GenResult]:
        return [f.result() for f in self.submit(requests)]

    def greedy_session(self, prompt_ids: list[int]) -> GreedySession:
        raise NotImplementedError(f"{self.name}: no greedy sessions (fast-exact needs one)")

    @abstractmethod
    def tokens_processed(self) -> int:
        ...

    def reset_prefix_cache(self) -> None:
        """Forget cached prefixes (a new episode)."""

    def close(self) -> None:
        ...

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def now_ns() -> int:
    return time.monotonic_ns()
