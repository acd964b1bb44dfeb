"""transformers engines: continuous batching (the default) and static batching (the contrast).

`ContinuousEngine` drives `init_continuous_batching` with an explicit `ContinuousBatchingConfig`
(the default sizing probes memory for 20-44 s) and block sharing on: requests of one frame share
the image + instruction + previous-trace prefix blocks. A dispatcher thread turns the manager's
results into futures, so any thread may submit (the async schedulers do).

`StaticEngine` runs each submission as one left-padded `generate` call: every row runs until the
longest is done, and the padding is counted in `tokens_processed` (the paper's 44 vs 26).
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import Future, ThreadPoolExecutor

import torch

from .base import Engine, GenRequest, GenResult, GreedySession, now_ns

log = logging.getLogger("ecot.reasoner.hf")


def _quiet_transformers() -> None:
    logging.getLogger("transformers.generation.continuous_batching").setLevel(logging.ERROR)
    from transformers.utils import logging as tlog
    tlog.set_verbosity_error()


def set_cpu_threads(policy, n: int) -> None:
    """Intra-op threads on CPU. A small decoder is op-overhead bound: one thread decodes faster
    than two on 2 cores (3.4 vs 5.5 ms per token, measured) and leaves a core to the bus."""
    if n > 0 and policy.lm.device.type == "cpu":
        torch.set_num_threads(n)


class HFGreedySession(GreedySession):
    """A DynamicCache-backed greedy sequence: each `advance` is one forward over pending + draft."""

    def __init__(self, lm, prompt_ids: list[int], lock: threading.Lock):
        from transformers import DynamicCache
        self.lm, self.lock, self.cache, self.seq_len = lm, lock, DynamicCache(), 0
        self._pending = int(self._feed(list(prompt_ids))[-1].argmax())

    @torch.no_grad()
    def _feed(self, ids: list[int]) -> torch.Tensor:
        x = torch.tensor([ids], device=self.lm.device)
        with self.lock:
            out = self.lm(input_ids=x, past_key_values=self.cache, use_cache=True)
        self.seq_len += len(ids)
        return out.logits[0]

    @property
    def pending(self) -> int:
        return self._pending

    def advance(self, draft: list[int]) -> list[int]:
        toks = [self._pending] + list(draft)
        start = self.seq_len
        preds = self._feed(toks).argmax(-1).tolist()
        n = 0
        while n < len(draft) and draft[n] == preds[n]:
            n += 1
        if n < len(draft):
            self.cache.crop(start + 1 + n)
            self.seq_len = start + 1 + n
        self._pending = int(preds[n])
        return toks[:1 + n]

    def force(self, ids: list[int]) -> None:
        self._pending = int(self._feed(list(ids))[-1].argmax())

    def rollback(self, n: int) -> None:
        if n > 0:
            self.seq_len -= n
            self.cache.crop(self.seq_len)


class ContinuousEngine(Engine):
    name = "transformers-cb"

    def __init__(self, policy, num_blocks: int = 1024, page_size: int = 16,
                 max_batch_tokens: int = 2048, prefix_sharing: bool = True, cpu_threads: int = 1,
                 use_cuda_graph: bool = False, auto_switch_to_flash: bool = False):
        super().__init__(policy)
        set_cpu_threads(policy, cpu_threads)
        from transformers import GenerationConfig
        from transformers.generation.configuration_utils import ContinuousBatchingConfig
        _quiet_transformers()
        gen = GenerationConfig(max_new_tokens=64, do_sample=False, eos_token_id=-1)
        cbc = ContinuousBatchingConfig(num_blocks=num_blocks, page_size=page_size,
                                       max_batch_tokens=max_batch_tokens,
                                       allow_block_sharing=prefix_sharing,
                                       # the image lookup is data-dependent: no graph capture
                                       use_cuda_graph=use_cuda_graph,
                                       # no kernel download attempts on an offline GPU host
                                       auto_switch_to_flash=auto_switch_to_flash)
        self._mgr = policy.lm.init_continuous_batching(generation_config=gen,
                                                       continuous_batching_config=cbc)
        self._mgr.warmup()
        self._hits: dict[str, int] = {}
        self._patch_prefix_hits()
        self._mgr.start()
        self._pending: dict[str, tuple[Future, GenRequest, int]] = {}
        self._lock = threading.Lock()
        self._session_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._dispatch, name="cb-dispatch", daemon=True)
        self._thread.start()

    def _patch_prefix_hits(self) -> None:
        """Records each request's prefix-cache match (tokens) as the manager finds it."""
        cache = getattr(getattr(self._mgr, "batch_processor", None), "cache", None)
        if cache is None or not hasattr(cache, "search_prefix_match"):
            log.warning("continuous batching: no prefix-match hook; cache hits read as 0")
            return
        inner = cache.search_prefix_match

        def search(request_id, prompt_ids):
            n = inner(request_id, prompt_ids)
            self._hits[request_id] = n
            return n

        cache.search_prefix_match = search

    def submit(self, requests: list[GenRequest]) -> list[Future]:
        futures = []
        for req in requests:
            fut: Future = Future()
            t0 = now_ns()
            with self._lock:
                rid = self._mgr.add_request(list(req.prompt_ids), max_new_tokens=req.max_new_tokens,
                                            eos_token_id=list(req.stop_ids) or -1)
                if rid is None:
                    fut.set_exception(RuntimeError("continuous batching refused the request"))
                else:
                    self._pending[rid] = (fut, req, t0)
            futures.append(fut)
        return futures

    def _dispatch(self) -> None:
        while not self._stop.is_set():
            out = self._mgr.get_result(timeout=0.05)
            if out is None or not out.is_finished():
                continue
            with self._lock:
                entry = self._pending.pop(out.request_id, None)
            if entry is None:
                continue
            fut, req, t0 = entry
            if out.error is not None:
                fut.set_exception(RuntimeError(f"generation failed: {out.error}"))
                continue
            fut.set_result(GenResult(ids=list(out.generated_tokens), prompt_len=len(req.prompt_ids),
                                     cached_tokens=self._hits.pop(out.request_id, 0),
                                     t_submit_ns=t0, t_done_ns=now_ns()))

    def greedy_session(self, prompt_ids: list[int]) -> GreedySession:
        return HFGreedySession(self.policy.lm, prompt_ids, self._session_lock)

    def tokens_processed(self) -> int:
        return self.policy.embedding.tokens_processed

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._mgr.stop(block=True, timeout=5)
        with self._lock:
            for fut, _, _ in self._pending.values():
                fut.set_exception(RuntimeError("engine closed"))
            self._pending.clear()


class StaticEngine(Engine):
    """Each submission is one left-padded batch; rows are trimmed to their own stop/budget."""
    name = "transformers-static"

    def __init__(self, policy, cpu_threads: int = 1, **_):
        super().__init__(policy)
        set_cpu_threads(policy, cpu_threads)
        _quiet_transformers()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="static-batch")
        self._session_lock = threading.Lock()

    def submit(self, requests: list[GenRequest]) -> list[Future]:
        batch = self._pool.submit(self._run, list(requests))
        futures = []
        for i in range(len(requests)):
            fut: Future = Future()
            batch.add_done_callback(lambda b, f=fut, i=i: f.set_result(b.result()[i])
                                    if b.exception() is None else f.set_exception(b.exception()))
            futures.append(fut)
        return futures

    @torch.no_grad()
    def _run(self, requests: list[GenRequest]) -> list[GenResult]:
        t0 = now_ns()
        lm, pad = self.policy.lm, int(self.policy.tokenizer.pad_token_id)
        width = max(len(r.prompt_ids) for r in requests)
        ids = torch.full((len(requests), width), pad, dtype=torch.long)
        mask = torch.zeros_like(ids)
        for i, r in enumerate(requests):
            ids[i, width - len(r.prompt_ids):] = torch.tensor(r.prompt_ids)
            mask[i, width - len(r.prompt_ids):] = 1
        forced = any(not r.stop_ids for r in requests)
        stops = sorted({s for r in requests for s in r.stop_ids})
        out = lm.generate(input_ids=ids.to(lm.device), attention_mask=mask.to(lm.device),
                          max_new_tokens=max(r.max_new_tokens for r in requests), do_sample=False,
                          eos_token_id=None if forced or not stops else stops, pad_token_id=pad)
        t1 = now_ns()
        return [GenResult(ids=_trim(out[i, width:].tolist(), r), prompt_len=len(r.prompt_ids),
                          t_submit_ns=t0, t_done_ns=t1) for i, r in enumerate(requests)]

    def greedy_session(self, prompt_ids: list[int]) -> GreedySession:
        return HFGreedySession(self.policy.lm, prompt_ids, self._session_lock)

    def tokens_processed(self) -> int:
        return self.policy.embedding.tokens_processed

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def _trim(ids: list[int], req: GenRequest) -> list[int]:
    ids = ids[:req.max_new_tokens]
    for j, t in enumerate(ids):
        if t in req.stop_ids:
            return ids[:j + 1]
    return ids
