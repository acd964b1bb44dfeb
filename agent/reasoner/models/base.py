"""`PolicyModel`: the one interface every engine drives, whatever the checkpoint layout.

An image enters the decoder as placeholder ids: each frame gets fresh ids `V + slot*P + k`
(V = embedding rows, P = image tokens) whose embeddings `ImageAwareEmbedding` looks up in the
`ImageTable`. A prompt is then a plain list of ids, so token-id engines (transformers' continuous
batching with block sharing) batch, cache and share prefixes correctly: a new frame never hits an
old frame's cached blocks, and all requests of one frame share the image prefix.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .. import ecot
from ..actions import ActionStats, ActionTokenizer

_SLOTS = 1 << 20  # frame slots before ids wrap (~58 h at 5 Hz; old blocks are long evicted)


class ImageTable:
    """Thread-safe map from placeholder ids to image embeddings; keeps the newest `keep` frames."""

    def __init__(self, base_id: int, tokens_per_image: int, keep: int = 8):
        self.base_id, self.tokens_per_image, self.keep = base_id, tokens_per_image, keep
        self._frames: OrderedDict[int, torch.Tensor] = OrderedDict()
        self._pixels: dict[int, np.ndarray] = {}
        self._next = 0
        self._lock = threading.Lock()

    def add(self, embeds: torch.Tensor, rgb: np.ndarray | None = None) -> tuple[int, ...]:
        """Registers one frame's [P, H] embeddings; returns its P placeholder ids."""
        assert embeds.shape[0] == self.tokens_per_image, embeds.shape
        with self._lock:
            slot = self._next
            self._next = (self._next + 1) % _SLOTS
            self._frames[slot] = embeds.detach()
            if rgb is not None:
                self._pixels[slot] = rgb
            while len(self._frames) > self.keep:
                old, _ = self._frames.popitem(last=False)
                self._pixels.pop(old, None)
        start = self.base_id + slot * self.tokens_per_image
        return tuple(range(start, start + self.tokens_per_image))

    def is_placeholder(self, token_id: int) -> bool:
        return token_id >= self.base_id

    def slot_of(self, token_id: int) -> int:
        return (token_id - self.base_id) // self.tokens_per_image

    def pixels(self, slot: int) -> np.ndarray | None:
        with self._lock:
            return self._pixels.get(slot)

    def lookup(self, ids: torch.Tensor) -> torch.Tensor:
        """[n] placeholder ids -> [n, H] embeddings."""
        rel = ids - self.base_id
        slots, k = rel // self.tokens_per_image, rel % self.tokens_per_image
        with self._lock:
            frames = {s: self._frames[s] for s in slots.unique().tolist()}
        if len(frames) == 1:
            (emb,) = frames.values()
            return emb[k]
        out = torch.empty(ids.shape[0], *next(iter(frames.values())).shape[1:],
                          dtype=next(iter(frames.values())).dtype, device=ids.device)
        for s, emb in frames.items():
            sel = slots == s
            out[sel] = emb[k[sel]]
        return out


class ImageAwareEmbedding(nn.Module):
    """The decoder's token embedding, with image placeholders resolved; counts tokens processed."""

    def __init__(self, inner: nn.Embedding, table: ImageTable):
        super().__init__()
        self.inner, self.table = inner, table
        self.weight = inner.weight  # tied heads and vLLM export read `.weight`
        self.tokens_processed = 0
        self._lock = threading.Lock()

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        with self._lock:
            self.tokens_processed += int(ids.numel())
        return self.embed(ids)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        """The embeddings of `ids` without counting them (prompt embeddings for vLLM)."""
        is_img = ids >= self.table.base_id
        out = self.inner(torch.where(is_img, torch.zeros_like(ids), ids))
        if bool(is_img.any()):
            out = out.clone()
            out[is_img] = self.table.lookup(ids[is_img]).to(out.dtype)
        return out


@dataclass
class PolicyModel:
    """A loaded policy: decoder + image encoder + tokenizer + action decoding."""
    name: str
    layout: str                       # "twin" | "openvla"
    lm: nn.Module                     # a transformers LlamaForCausalLM (embeddings wrapped)
    tokenizer: object
    actions: ActionTokenizer
    stats: ActionStats | None
    num_image_tokens: int
    encoder: object                   # callable: (uint8 HxWx3 (224), proprio | None) -> [P, H]
    ckpt_dir: Path
    order: tuple[str, ...] = ecot.BRIDGE_ORDER
    tag_ids: dict[str, tuple[int, ...]] = field(default_factory=dict)
    images: ImageTable | None = None
    llm_dir: Path | None = None       # a plain Llama directory (vLLM prompt-embeds serving)
    random_init: bool = False         # a tiny random checkpoint: step lengths are forced
    proprio_dims: int = 0             # the arm's state it takes with each image (0: none)
    proprio_mean: tuple[float, ...] = ()  # its training data's mean state (a neutral input)
    # The layout heads' reader (models/heads.py): a 224x224x3 uint8 frame -> its `Layout`;
    # None: the decoder writes VISIBLE OBJECTS and GRIPPER POSITION itself.
    read_layout: object = None
    # (moves) -> a reader like read_layout over the frame and its copies moved by the moves,
    # fused (agent/reasoner/layoutshift.py; `policy.heads_shift_px`); None without layout heads.
    read_shifted: object = None
    # GRIPPER POSITION's points as trained (config.json's "gripper_points"; 0: the recorded
    # path). With 1 the heads write that step whole, else its opening.
    gripper_points: int = 0
    # The relation head (models/relation.py, with the layout heads): MOVE REASONING's opening,
    # the subtask's object's side of the gripper; None: the decoder writes the whole step.
    relate: object = None
    # The stage head (models/stage.py, with the layout heads): SUBTASK REASONING and SUBTASK
    # read off the heads' numbers and the arm's state; None: the decoder writes them.
    stage: object = None
    # Its actions' rotation was never trained (config.json "position_only": a twin policy on
    # `--no-turn` demonstrations); `policy.rotation: auto` then holds the orientation.
    position_only: bool = False

    @property
    def bos_id(self) -> int:
        return int(self.tokenizer.bos_token_id)

    @property
    def eos_id(self) -> int:
        return int(self.tokenizer.eos_token_id)

    @property
    def embedding(self) -> ImageAwareEmbedding:
        return self.lm.get_input_embeddings()

    @torch.no_grad()
    def encode_image(self, rgb224: np.ndarray, proprio=None) -> tuple[int, ...]:
        """A 224x224x3 uint8 frame (with the arm's state, for a policy that takes it) -> its
        placeholder ids (embeddings registered)."""
        if self.proprio_dims and (proprio is None or len(proprio) != self.proprio_dims):
            raise ValueError(f"{self.name} takes the arm's state ({self.proprio_dims} values) "
                             f"with each image; got {proprio!r}")
        return self.images.add(self.encoder(rgb224, proprio if self.proprio_dims else None),
                               rgb224)

    def content_ids(self, text: str) -> list[int]:
        """A step's content as trained: `" " + text` tokenised; none for an empty step."""
        return list(self.tokenizer.encode(" " + text, add_special_tokens=False)) if text else []

    def written_steps(self, rgb224: np.ndarray, layout=None
                      ) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
        """(whole, opening): what the layout heads write for this frame, as content ids. `whole`:
        steps written entirely (VISIBLE OBJECTS), no request; `opening`: the first tokens of a
        step the decoder goes on with (GRIPPER POSITION's `[x, y,`; the whole `[x, y]` for a
        checkpoint trained on one point, in `whole`). Both empty without heads. `layout`: the
        frame's, where the caller has read it already."""
        if self.read_layout is None:
            return {}, {}
        lay = self.read_layout(rgb224) if layout is None else layout
        whole = {ecot.VISIBLE: self.content_ids(lay.visible_text())}
        if not lay.gripper_px:
            return whole, {}
        if self.gripper_points == 1:
            return {**whole, ecot.GRIPPER: self.content_ids(lay.gripper_text())}, {}
        return whole, {ecot.GRIPPER: self.content_ids(lay.gripper_prefix())}

    def relation_ids(self, layout, subtask_ids: list[int], proprio) -> list[int]:
        """MOVE REASONING's opening from the relation head for this frame's `layout` under the
        trace's SUBTASK (content ids), as content ids; [] where the decoder writes it all."""
        if self.relate is None or layout is None:
            return []
        from .relation import relation_opening
        return self.content_ids(relation_opening(self.relate, layout, self.decode(subtask_ids),
                                                 proprio))

    def stage_ids(self, layout, plan_ids: list[int], proprio, hold=None) -> dict[str, list[int]]:
        """SUBTASK REASONING's and SUBTASK's content ids from the stage head for this frame's
        `layout` under the trace's PLAN (content ids); {} where the decoder writes them.
        `hold`: the episode's StageHold (stagehold.py), or None for the head's own pick."""
        if self.stage is None or layout is None:
            return {}
        from .stage import stage_steps
        return {tag: self.content_ids(text) for tag, text in
                stage_steps(self.stage, layout, self.decode(plan_ids), proprio, hold).items()}

    def prefix_ids(self, instruction: str, image_ids: tuple[int, ...]) -> list[int]:
        """[BOS] + image + prompt text up to `ASSISTANT:` (the first tag comes next)."""
        text = self.tokenizer.encode(ecot.prompt_text(instruction), add_special_tokens=False)
        return [self.bos_id, *image_ids, *text]

    def decode(self, ids) -> str:
        return self.tokenizer.decode([i for i in ids if i < self.actions.vocab_size],
                                     skip_special_tokens=False).strip()

    def stop_ids(self) -> tuple[int, ...]:
        """Ids that end a reasoning step: any single-token tag, EOS, and the action tokens. A
        reasoning step never holds an action token; a model that writes one has left ECoT's
        format (twin checkpoints off their data do, low down: "close gripper,<act_255>...")
        and would write action tokens up to the step's cap, a second of decoding on a CPU.
        Stopped there, the step keeps the text before it and the next tag follows."""
        a = self.actions
        return tuple(t[0] for t in self.tag_ids.values() if len(t) == 1) + (self.eos_id,) + \
            tuple(range(a.first_id, a.vocab_size))


def wrap_embeddings(lm: nn.Module, num_image_tokens: int, keep: int = 16) -> ImageTable:
    inner = lm.get_input_embeddings()
    if isinstance(inner, ImageAwareEmbedding):
        return inner.table
    table = ImageTable(inner.weight.shape[0], num_image_tokens, keep)
    lm.set_input_embeddings(ImageAwareEmbedding(inner, table))
    return table
