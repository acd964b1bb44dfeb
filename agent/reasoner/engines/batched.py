"""The transformers engine: continuous batching over a transformers Llama's own layers.

transformers' `init_continuous_batching` re-gathers every row's paged cache into a padded batch
at each step; on a CPU, with a decoder as small as the twin's, that copy is most of the step, and
a batch of rows costs nearly as many times one row. This engine keeps a fixed KV pool instead:

    pool    per layer, K and V of shape [rows, kv_heads, max_len, head_dim], preallocated
    rows    the live requests sit in slots 0..n-1 (a finished row's slot takes the last row),
            so a decode step attends over a view of the pool: no copy per step
    step    one forward of the n rows' newest tokens, positions per row, a length mask per row
    admit   a new request's prompt: its longest common prefix with a recently prefilled prompt
            is copied from that prompt's KV (the frame's image + instruction + previous trace,
            which all requests of one Fast ECoT step share), the rest but its last token is
            prefilled alone, and the last token runs in the next step with the other rows

The layers run exactly as the model defines them (its projections, norms, rotary embedding and
MLP modules, so a quantized Linear is used as is); only the cache and the batching are ours.
Greedy decoding; the image placeholder ids resolve in the model's embedding as everywhere.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from .base import Engine, GenRequest, GenResult, now_ns
from .hf import HFGreedySession, set_cpu_threads

log = logging.getLogger("ecot.reasoner.batched")


@dataclass
class _Row:
    req: GenRequest
    fut: Future
    t_submit_ns: int
    length: int = 0                 # tokens in this row's cache
    last: int = 0                   # the newest token, not yet in the cache
    out: list[int] = field(default_factory=list)
    cached: int = 0


class _Decoder:
    """The model's layers over the KV pool. Not thread-safe: the engine's loop owns it."""

    def __init__(self, lm, max_rows: int, max_len: int):
        from transformers.models.llama.modeling_llama import apply_rotary_pos_emb
        self.lm, self.rope = lm, apply_rotary_pos_emb
        cfg = lm.config
        self.layers = lm.model.layers
        self.n_heads = cfg.num_attention_heads
        self.n_kv = getattr(cfg, "num_key_value_heads", None) or self.n_heads
        self.head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // self.n_heads
        self.max_rows = max_rows
        p = next(lm.parameters())
        dtype = p.dtype if p.is_floating_point() else torch.float32
        shape = (max_rows, self.n_kv, max_len, self.head_dim)
        self.k = [torch.zeros(shape, dtype=dtype, device=p.device) for _ in self.layers]
        self.v = [torch.zeros(shape, dtype=dtype, device=p.device) for _ in self.layers]
        self.device = p.device

    @torch.no_grad()
    def forward(self, ids: torch.Tensor, slots: list[int], starts: list[int]) -> torch.Tensor:
        """ids [B, T]: row b's T new tokens at positions starts[b].., written to pool slot
        slots[b]; attends over each row's cache up to its own position. Returns the last
        position's logits [B, vocab]. Slots 0..B-1 (the loop's layout) attend over a view of
        the pool; other slots over a gathered copy."""
        b, t = ids.shape
        x = self.lm.get_input_embeddings()(ids)
        start = torch.tensor(starts, device=self.device)
        pos = start[:, None] + torch.arange(t, device=self.device)[None]
        cos, sin = self.lm.model.rotary_emb(x, pos)
        span = int(max(starts)) + t
        # allowed[b, i, j]: key j is at or before row b's query i. Additive (0 / -inf): on a
        # CPU the fused attention runs 1.6x faster with it than with a boolean mask at 8 rows.
        allowed = torch.arange(span, device=self.device)[None, None, :] <= pos[:, :, None]
        mask = torch.zeros(allowed.shape, dtype=x.dtype, device=self.device).masked_fill_(
            ~allowed, float("-inf"))[:, None]                    # [B, 1, T, span]
        contiguous = slots == list(range(b))
        slot_idx = torch.tensor(slots, device=self.device)
        for li, layer in enumerate(self.layers):
            attn = layer.self_attn
            h = layer.input_layernorm(x)
            q = attn.q_proj(h).view(b, t, self.n_heads, self.head_dim).transpose(1, 2)
            k = attn.k_proj(h).view(b, t, self.n_kv, self.head_dim).transpose(1, 2)
            v = attn.v_proj(h).view(b, t, self.n_kv, self.head_dim).transpose(1, 2)
            q, k = self.rope(q, k, cos, sin)
            kp, vp = self.k[li], self.v[li]
            if t == 1:                                           # a decode step: one scatter
                kp[slot_idx, :, start] = k[:, :, 0]
                vp[slot_idx, :, start] = v[:, :, 0]
            else:
                for r in range(b):
                    s, p0 = slots[r], starts[r]
                    kp[s, :, p0:p0 + t] = k[r]
                    vp[s, :, p0:p0 + t] = v[r]
            if contiguous:
                keys, vals = kp[:b, :, :span], vp[:b, :, :span]
            else:
                keys, vals = kp[slots, :, :span], vp[slots, :, :span]
            o = F.scaled_dot_product_attention(q, keys, vals, attn_mask=mask,
                                               enable_gqa=self.n_kv != self.n_heads)
            x = x + attn.o_proj(o.transpose(1, 2).reshape(b, t, -1))
            x = x + layer.mlp(layer.post_attention_layernorm(x))
        return self.lm.lm_head(self.lm.model.norm(x[:, -1]))

    def copy_prefix(self, src: list[torch.Tensor], n: int, slot: int) -> None:
        for li in range(len(self.layers)):
            self.k[li][slot, :, :n] = src[0][li][:, :n]
            self.v[li][slot, :, :n] = src[1][li][:, :n]

    def snapshot(self, slot: int, n: int):
        return ([k[slot, :, :n].clone() for k in self.k], [v[slot, :, :n].clone() for v in self.v])

    def move(self, src: int, dst: int, n: int) -> None:
        for pool in (*self.k, *self.v):
            pool[dst, :, :n] = pool[src, :, :n]


class BatchedEngine(Engine):
    name = "transformers"
    admits_in_order = True

    def __init__(self, policy, max_rows: int = 16, max_len: int = 0, prefix_cache: int = 4,
                 cpu_threads: int = 1, **_):
        super().__init__(policy)
        set_cpu_threads(policy, cpu_threads)
        cfg = policy.lm.config
        limit = int(getattr(cfg, "max_position_embeddings", 2048))
        self.max_len = min(limit, max_len or 2048)
        self._dec = _Decoder(policy.lm, max_rows, self.max_len)
        self._prefixes: OrderedDict[tuple[int, ...], tuple] = OrderedDict()
        self._prefix_keep = prefix_cache
        self._queue: list[_Row] = []
        self._rows: list[_Row] = []
        self._cv = threading.Condition()
        self._stop = False
        self._session_lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="batched-decode", daemon=True)
        self._thread.start()

    # -- the seam ------------------------------------------------------------------------

    def submit(self, requests: list[GenRequest]) -> list[Future]:
        futures = []
        with self._cv:
            for req in requests:
                fut: Future = Future()
                if self._stop:
                    fut.set_exception(RuntimeError("engine closed"))
                elif len(req.prompt_ids) + req.max_new_tokens > self.max_len:
                    fut.set_exception(ValueError(
                        f"prompt {len(req.prompt_ids)} + budget {req.max_new_tokens} tokens "
                        f"exceeds the engine's max_len {self.max_len}"))
                else:
                    self._queue.append(_Row(req, fut, now_ns()))
                futures.append(fut)
            self._cv.notify()
        return futures

    def greedy_session(self, prompt_ids: list[int]):
        return HFGreedySession(self.policy.lm, prompt_ids, self._session_lock)

    def tokens_processed(self) -> int:
        return self.policy.embedding.tokens_processed

    def reset_prefix_cache(self) -> None:
        with self._cv:
            self._prefixes.clear()

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=5)
        with self._cv:
            for row in self._queue + self._rows:
                if not row.fut.done():
                    row.fut.set_exception(RuntimeError("engine closed"))
            self._queue.clear()
            self._rows.clear()

    # -- the loop ------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._stop and not self._queue and not self._rows:
                    self._cv.wait()
                if self._stop:
                    return
                free = self._dec.max_rows - len(self._rows)
                admit, self._queue = self._queue[:free], self._queue[free:]
            try:
                with self._session_lock:
                    for row in admit:
                        self._admit(row)
                    if self._rows:
                        self._step()
            except Exception as exc:  # noqa: BLE001 - every waiting future learns of it
                log.exception("batched decode failed")
                for row in self._rows + admit:  # live, and admitted (or being admitted) now
                    if not row.fut.done():
                        row.fut.set_exception(exc)
                self._rows.clear()

    def _admit(self, row: _Row) -> None:
        """The prompt into a free slot: its cached prefix copied, the rest but its last token
        prefilled; the last token then runs in the next decode step with the other rows (a
        Fast ECoT fan's N+1 prompts, all inside the warmed one, cost one batched step)."""
        prompt = list(row.req.prompt_ids)
        slot = len(self._rows)
        n, src = self._longest_prefix(prompt)
        n = min(n, len(prompt) - 1)
        if n > 0:
            self._dec.copy_prefix(src, n, slot)
        if n < len(prompt) - 1:
            self._dec.forward(torch.tensor([prompt[n:-1]], device=self._dec.device), [slot], [n])
            self._remember(prompt[:-1], slot)
        row.length, row.last, row.cached = len(prompt) - 1, prompt[-1], n
        self._rows.append(row)

    def _step(self) -> None:
        """One decode step of every live row; of the priority rows only, while there are any
        (the others' slots are left as they are)."""
        slots = [i for i, r in enumerate(self._rows) if r.req.priority] or \
            list(range(len(self._rows)))
        rows = [self._rows[i] for i in slots]
        ids = torch.tensor([[r.last] for r in rows], device=self._dec.device)
        logits = self._dec.forward(ids, slots, [r.length for r in rows])
        nxt = logits.argmax(-1).tolist()
        for r in rows:          # every row's newest token is in the cache before any row moves
            r.length += 1
        for r, tok in zip(rows, nxt):
            self._emit(r, tok)

    def _emit(self, row: _Row, tok: int) -> None:
        """Appends the greedy token; finishes the row at a stop id or its budget."""
        row.out.append(tok)
        row.last = tok
        req = row.req
        if (req.stop_ids and tok in req.stop_ids) or len(row.out) >= req.max_new_tokens:
            self._finish(row)

    def _finish(self, row: _Row) -> None:
        i = self._rows.index(row)
        last = len(self._rows) - 1
        if i != last:                               # keep live rows in slots 0..n-1
            moved = self._rows[last]
            self._dec.move(last, i, moved.length)
            self._rows[i] = moved
        self._rows.pop()
        row.fut.set_result(GenResult(ids=row.out, prompt_len=len(row.req.prompt_ids),
                                     cached_tokens=row.cached, t_submit_ns=row.t_submit_ns,
                                     t_done_ns=now_ns()))

    # -- the prefix cache ----------------------------------------------------------------

    def _longest_prefix(self, prompt: list[int]):
        best, best_kv = 0, None
        with self._cv:
            entries = list(self._prefixes.items())
        for key, kv in entries:
            n = 0
            for a, b in zip(key, prompt):
                if a != b:
                    break
                n += 1
            if n > best:
                best, best_kv = n, kv
        return best, best_kv

    def _remember(self, prompt: list[int], slot: int) -> None:
        key = tuple(prompt)
        with self._cv:
            if key in self._prefixes:
                self._prefixes.move_to_end(key)
                return
        kv = self._dec.snapshot(slot, len(prompt))
        with self._cv:
            self._prefixes[key] = kv
            while len(self._prefixes) > self._prefix_keep:
                self._prefixes.popitem(last=False)
