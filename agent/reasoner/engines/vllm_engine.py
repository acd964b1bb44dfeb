"""vLLM engines: the async engine (continuous batching, any thread may submit) and the offline
`LLM` (one synchronous batch per call). Both with automatic prefix caching.

Twin layout: served by **prompt embeddings**. The image encoder and the token embedding run
here (the table that resolves the image placeholders), and vLLM's stock `LlamaForCausalLM` loads
the checkpoint's `llm/` directory with `enable_prompt_embeds=True`. vLLM hashes each prompt-embeds
block into its prefix-cache key, so the N+1 requests of a frame share the cached image +
instruction + trace prefix, and a new frame (new embeddings) never hits an old one's blocks.
No vLLM model registration is needed, so the twin stays trainable plain PyTorch and survives
vLLM's internal multimodal API churn; vLLM's OpenVLA class accepts only the 7B's timm backbones.

OpenVLA/ECoT layout: vLLM's upstream `OpenVLAForActionPrediction` (needs `timm`), prompts as
[BOS] + text ids with the frame as multi-modal data.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import threading
from concurrent.futures import Future

import torch

from .base import Engine, GenRequest, GenResult, now_ns

DTYPE_NAMES = {torch.float32: "float32", torch.bfloat16: "bfloat16", torch.float16: "float16"}


def engine_args(policy, max_model_len: int = 1024, max_num_seqs: int = 16, kv_cache_gib: int = 1,
                block_size: int = 32, **extra) -> dict:
    """Prefix caching hits whole blocks: 32-token blocks (the CPU default is 128; its attention
    needs multiples of 32) let a frame's requests share all but the tail of their prefix."""
    os.environ.setdefault("VLLM_CPU_KVCACHE_SPACE", str(kv_cache_gib))
    dtype = DTYPE_NAMES[policy.embedding.inner.weight.dtype]
    common = dict(enable_prefix_caching=True, max_model_len=max_model_len, block_size=block_size,
                  max_num_seqs=max_num_seqs, dtype=dtype, seed=0, **extra)
    if policy.layout == "twin":
        return dict(model=str(policy.llm_dir), skip_tokenizer_init=True,
                    enable_prompt_embeds=True, **common)
    return dict(model=str(policy.ckpt_dir), trust_remote_code=True, **common)


class _Prompts:
    """GenRequest -> vLLM prompt: prompt embeddings (twin) or ids + image (OpenVLA)."""

    def __init__(self, policy):
        self.policy = policy

    @torch.no_grad()
    def __call__(self, req: GenRequest):
        if self.policy.layout == "twin":
            ids = torch.tensor(req.prompt_ids)
            return {"prompt_embeds": self.policy.embedding.embed(ids).contiguous()}
        table = self.policy.images
        img = [i for i in req.prompt_ids if table.is_placeholder(i)]
        text = [i for i in req.prompt_ids if not table.is_placeholder(i)]
        from PIL import Image
        return {"prompt_token_ids": text,
                "multi_modal_data": {"image": Image.fromarray(table.pixels(table.slot_of(img[0])))}}

    @staticmethod
    def sampling(req: GenRequest):
        from vllm import SamplingParams
        return SamplingParams(temperature=0.0, max_tokens=req.max_new_tokens,
                              stop_token_ids=list(req.stop_ids), ignore_eos=not req.stop_ids,
                              detokenize=False)


def _result(req: GenRequest, out, t0: int) -> GenResult:
    ids = list(out.outputs[0].token_ids)
    return GenResult(ids=ids, prompt_len=len(req.prompt_ids),
                     cached_tokens=int(out.num_cached_tokens or 0), t_submit_ns=t0,
                     t_done_ns=now_ns())


class VllmEngine(Engine):
    """`AsyncLLM` on its own event-loop thread; `submit` returns concurrent futures at once."""
    name = "vllm"

    def __init__(self, policy, cpu_threads: int = 1, **opts):
        super().__init__(policy)
        from vllm import AsyncEngineArgs

        from .hf import set_cpu_threads
        set_cpu_threads(policy, cpu_threads)  # the in-process encoder / verifier: leave vLLM the cores
        from vllm.v1.engine.async_llm import AsyncLLM
        self._prompts = _Prompts(policy)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="vllm-loop", daemon=True)
        self._thread.start()
        args = AsyncEngineArgs(**engine_args(policy, **opts))
        self._llm = self._call(self._make(AsyncLLM, args))
        self._ids = itertools.count()
        self._processed = 0
        self._lock, self._lock_session = threading.Lock(), threading.Lock()

    async def _make(self, cls, args):
        return cls.from_engine_args(args)

    def _call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result()

    async def _generate(self, req: GenRequest, prompt, t0: int) -> GenResult:
        final = None
        async for out in self._llm.generate(prompt, self._prompts.sampling(req),
                                            request_id=f"r{next(self._ids)}"):
            final = out
        res = _result(req, final, t0)
        with self._lock:
            self._processed += res.prompt_len - res.cached_tokens + len(res.ids)
        return res

    def submit(self, requests: list[GenRequest]) -> list[Future]:
        t0 = now_ns()
        return [asyncio.run_coroutine_threadsafe(self._generate(r, self._prompts(r), t0), self._loop)
                for r in requests]

    def tokens_processed(self) -> int:
        with self._lock:
            return self._processed + self.policy.embedding.tokens_processed

    def greedy_session(self, prompt_ids: list[int]):
        """fast-exact's verifier runs on the in-process decoder (vLLM has no incremental
        verify-a-draft call; the equality test pins both to the same greedy tokens)."""
        from .hf import HFGreedySession
        return HFGreedySession(self.policy.lm, prompt_ids, self._lock_session)

    def reset_prefix_cache(self) -> None:
        self._call(self._llm.reset_prefix_cache())

    def close(self) -> None:
        if self._llm is None:
            return
        self._llm.shutdown()
        self._llm = None  # no second shutdown from __del__ at interpreter exit
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)


class VllmOfflineEngine(Engine):
    """The offline `LLM`: each `submit` is one `generate` call over its requests (serialised)."""
    name = "vllm-offline"

    def __init__(self, policy, **opts):
        super().__init__(policy)
        from vllm import LLM
        self._prompts = _Prompts(policy)
        self._llm = LLM(**engine_args(policy, **opts))
        self._lock = threading.Lock()
        self._processed = 0

    def submit(self, requests: list[GenRequest]) -> list[Future]:
        t0 = now_ns()
        with self._lock:
            outs = self._llm.generate([self._prompts(r) for r in requests],
                                      [self._prompts.sampling(r) for r in requests], use_tqdm=False)
        futures = []
        for req, out in zip(requests, outs):
            res = _result(req, out, t0)
            self._processed += res.prompt_len - res.cached_tokens + len(res.ids)
            fut: Future = Future()
            fut.set_result(res)
            futures.append(fut)
        return futures

    def tokens_processed(self) -> int:
        return self._processed

    def reset_prefix_cache(self) -> None:
        self._llm.reset_prefix_cache()

    def close(self) -> None:
        self._llm = None
