"""The training loop: AdamW, warm-up + cosine, bf16 autocast on CPU, atomic checkpoints, exact
resume (model, optimiser, step, every RNG), a JSONL log with the loss per reasoning tag.

Files under `out/`:
    tokenizer/            the BPE trained on the demonstrations' text (fixed at the first start)
    state.pt              model + optimiser + step + RNG states (written to a temp file, renamed)
    export/               the latest weights in the twin checkpoint layout (TwinPolicy.load)
    log.jsonl             {"step", "loss", "loss_by_tag", "tokens_per_s", ...} and {"val_loss", ...}
    loss.png              the loss curve (report.py)
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from agent.reasoner import ecot

from . import data as D


@dataclass(frozen=True)
class TrainConfig:
    data: str                    # the demonstrations directory (LeRobot v2.1 layout), or a comma
                                 # list `DIR,DIR2*K` (data.parse_data_spec)
    out: str                     # the run directory
    steps: int = 3000            # total optimiser steps (a resumed run continues up to this)
    batch_size: int = 16         # sequences per step
    lr: float = 1e-3             # peak learning rate
    min_lr: float = 1e-4         # the cosine ends here
    warmup: int = 100            # linear warm-up steps
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    action_weight: float = 2.0   # loss weight of the 7 action tokens + EOS against a trace token
    stale_prob: float = 0.15     # share of action-only examples on an earlier step's trace
    seed: int = 0
    threads: int = 2             # torch intra-op threads
    bf16: bool = True            # bf16 autocast on CPU (the command's default: `native_bf16()`)
    log_every: int = 10
    ckpt_every: int = 200
    val_episodes: int = 6        # episodes held out for the validation loss
    max_episodes: int = 0        # 0: all complete episodes
    hidden: int = 256            # decoder width (head_dim 64)
    layers: int = 4              # decoder layers
    # The defaults are twin-v1's recipe; the conv stem and augmentation were tried after it and
    # did no better (its model card).
    vision_stem: str = "patch"   # "patch" (ViT patches, 64 image tokens) or "conv" (a CNN, 49)
    shift_px: int = 0            # image augmentation: random shift up to this many pixels
    brightness: float = 0.0      # image augmentation: brightness factor 1 +- this
    shift_labels: bool = False   # with shift_px: the trace's boxes and gripper points move with
                                 # the image (else they stay: a <= shift_px error)
    init_from: str = ""          # a twin checkpoint that starts the run: its decoder and tokenizer,
                                 # and its vision tower where the shapes match
    box_weight: float = 0.0      # weight of the auxiliary box loss: a linear head on the vision
                                 # tower's tokens classifies which object's box, or the gripper's
                                 # pixel, covers each patch (data.patch_labels; aux.py)
    state_weight: float = 0.0    # weight of the auxiliary state loss: a linear map from the image
                                 # tokens to the TCP's position and the gripper's opening (aux.py)
    point_weight: float = 0.0    # weight of the auxiliary point loss: per image token, where each
                                 # nearby object's box centre and the gripper's pixel are, to a
                                 # fraction of a patch (data.point_targets; aux.py)
                                 # The heads are training-only, not in the checkpoint.
    proprio: bool = False        # the policy takes the arm's TCP x, y, z and the hand's opening
                                 # (observation.state) as one more input after the image
    proprio_noise_m: float = 0.005  # with proprio: Gaussian noise (m) on the TCP position input
    vision_only: bool = False    # train the vision tower alone on the auxiliary heads (box, point,
                                 # state), no decoder pass: ~10x the images a second, for the
                                 # many epochs the tower's small-object places need (session 11)
    image_pos: bool = False      # a learned embedding of each image token's grid place after the
                                 # projector (TwinConfig.image_pos; session 11)
    freeze_vision: bool = False  # keep the vision tower as it starts (--init-from a vision-only
                                 # run): the decoder, projector and proprio embedding train;
                                 # with vision_only the auxiliary heads alone train on it
    side_weight: float = 1.0     # training-loss weight of MOVE REASONING's side words (the
                                 # token that tells "left" from "right", data.side_token_ids;
                                 # session 14); the validation loss keeps 1
    relation_weight: float = 1.0  # the same for the tokens that decide which sides MOVE
                                 # REASONING's relation names (data.relation_token_ids: "Ġto",
                                 # ",", " and", ...; session 26)
    number_embed: float = 0.0    # add to each number token's embedding row (tied: its output
                                 # row too) the sines and cosines of its value, this many times
                                 # the rows' mean norm (0: off; session 14): "156 > 128" becomes
                                 # linear in the embeddings the side words are read from
    number_sigma_px: float = 0.0  # train the coordinates' number tokens (VISIBLE OBJECTS'
                                 # boxes, GRIPPER POSITION's points) toward a Gaussian this many
                                 # pixels wide over the neighbouring values of the same form, not
                                 # the one token: 93 for 94 is a near miss, not another class
                                 # (`number_targets`; 0: off; session 23). Validation keeps the
                                 # plain cross-entropy
    side_flip: float = 0.0       # the share of examples whose trace has its target's box
                                 # mirrored about the gripper's column and the sideways side
                                 # word swapped to match, labelled up to that word (data.
                                 # flip_side; gripper-first order; session 20)
    side_flip_full: bool = False  # with side_flip: mirror the flipped examples' sideways world
                                 # too (the gripper's next points, the move's left/right, the
                                 # action's y) and label all but the mirrored box (session 21)
    gripper_points: int = 0      # GRIPPER POSITION's points kept (data.keep_points; 0: all;
                                 # 1: the gripper's place alone, which the layout heads write
                                 # whole; session 25), written to the checkpoint's config.json
    order: str = "bridge"        # the trace's order of reasoning steps (ecot.ORDERS), written to
                                 # the checkpoint's config.json for the reasoner to follow


def lr_at(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * frac))


def split_episodes(episodes, n_val: int, seed: int, weights=None):
    """A seeded hold-out of whole episodes (never the only ones). `weights`: how many times
    each training episode is repeated (a held-out one appears once)."""
    n_val = min(n_val, max(0, len(episodes) - 1))
    val_idx = set(np.random.default_rng(seed + 7).choice(len(episodes), n_val, replace=False).tolist())
    weights = weights or [1] * len(episodes)
    train = [ep for i, ep in enumerate(episodes) if i not in val_idx for _ in range(weights[i])]
    val = [ep for i, ep in enumerate(episodes) if i in val_idx]
    return train, val


def renumber(episodes):
    for ei, ep in enumerate(episodes):
        for s in ep:
            s.episode = ei
    return episodes


def native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX tiles). Elsewhere torch
    emulates it: the conv tower's training step at batch 16 took 5.4-5.9 s under bf16 autocast
    against 0.7-0.9 s in fp32 on an AVX2 EPYC."""
    import torch
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


def label_weights(labels, groups, action_weight: float, side_ids=(), side_weight: float = 1.0,
                  relation_ids=(), relation_weight: float = 1.0):
    """Each label's loss weight: 0 where ignored, `action_weight` on the ACTION group's,
    `side_weight` on a side word (`side_ids`) of MOVE REASONING's, `relation_weight` on its
    tokens that decide which sides are named (`relation_ids`), 1 elsewhere."""
    import torch
    w = (labels != D.IGNORE).float()
    w = w * torch.where(groups == D.GROUP_INDEX[ecot.ACTION], action_weight, 1.0)
    move = groups == D.GROUP_INDEX[ecot.MOVE_REASONING]
    for ids, weight in ((side_ids, side_weight), (relation_ids, relation_weight)):
        if ids and weight != 1.0:
            w = w * torch.where(torch.isin(labels, torch.tensor(ids)) & move, weight, 1.0)
    return w


def number_targets(tokenizer, sigma_px: float):
    """(is_number, soft): a (vocab,) bool tensor of the number tokens (`number_token_values`)
    and a (vocab, vocab) float tensor whose row of a number token is a Gaussian of `sigma_px`
    over the values of the tokens of its form (with or without the byte-level space), summing
    to 1 and peaked at its own value; other rows are 0."""
    import torch
    from agent.reasoner.tokenizer import number_token_values
    values = number_token_values(tokenizer)
    if not values:
        raise ValueError("number_sigma_px: the tokenizer has no number tokens; set it to 0")
    vocab = {i: t for t, i in tokenizer.get_vocab().items()}
    n = len(tokenizer)
    is_number, soft = torch.zeros(n, dtype=torch.bool), torch.zeros(n, n)
    for spaced in (False, True):
        ids = [i for i in values if vocab[i].startswith("\u0120") == spaced]
        if not ids:
            continue
        v = torch.tensor([values[i] for i in ids], dtype=torch.float32)
        g = torch.exp(-0.5 * ((v[:, None] - v[None, :]) / sigma_px) ** 2)
        soft[torch.tensor(ids)[:, None], torch.tensor(ids)[None, :]] = g / g.sum(1, keepdim=True)
        is_number[ids] = True
    return is_number, soft


def losses(model, batch, action_weight: float, bf16: bool, side_ids=(), side_weight: float = 1.0,
           numbers=None, relation_ids=(), relation_weight: float = 1.0):
    """(weighted mean loss, per-group CE sums, per-group counts, tokens run). `numbers`
    (`number_targets`' pair): the coordinates' number labels are trained toward their soft
    rows instead; the per-group sums stay the plain cross-entropy."""
    import torch
    import torch.nn.functional as F
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(batch["input_ids"], batch["pixel_values"], batch["attention_mask"],
                    proprio=batch.get("proprio"))
    n_img = out.logits.shape[1] - batch["input_ids"].shape[1]
    logits = out.logits[:, n_img:-1].float()     # position of ids[j] predicts ids[j + 1]
    labels, groups = batch["labels"][:, 1:], batch["groups"][:, 1:]
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1),
                         ignore_index=D.IGNORE, reduction="none").view_as(labels)
    valid = labels != D.IGNORE
    w = label_weights(labels, groups, action_weight, side_ids, side_weight, relation_ids,
                      relation_weight)
    trained = ce
    if numbers is not None:
        is_number, soft = numbers
        coords = torch.isin(groups, torch.tensor([D.GROUP_INDEX[ecot.VISIBLE],
                                                  D.GROUP_INDEX[ecot.GRIPPER]]))
        hit = valid & coords & is_number[labels.clamp_min(0)]
        if hit.any():
            soft_ce = -(soft[labels[hit]] * F.log_softmax(logits[hit], -1)).sum(-1)
            trained = ce.masked_scatter(hit, soft_ce)
    loss = (trained * w).sum() / w.sum().clamp_min(1.0)
    g = groups.clamp_min(0)
    sums = torch.zeros(len(D.GROUPS)).scatter_add_(0, g[valid], ce[valid].detach())
    counts = torch.zeros(len(D.GROUPS)).scatter_add_(0, g[valid], torch.ones_like(ce[valid]))
    tokens = int(batch["attention_mask"].sum()) + n_img * labels.shape[0]
    return loss, sums, counts, tokens


def by_tag(sums, counts) -> dict:
    return {D.GROUPS[i].rstrip(":"): round(float(sums[i] / counts[i]), 4)
            for i in range(len(D.GROUPS)) if counts[i] > 0}


class Trainer:
    def __init__(self, cfg: TrainConfig, episodes, stats: dict, tokenizer, log=print,
                 weights=None):
        import torch
        from agent.reasoner.models.twin import TwinConfig, TwinPolicy
        self.cfg, self.stats, self.tok, self.log = cfg, stats, tokenizer, log
        self.out = Path(cfg.out)
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        random.seed(cfg.seed)
        train, val = split_episodes(episodes, cfg.val_episodes, cfg.seed, weights)
        if cfg.order not in ecot.ORDERS:
            raise ValueError(f"order = {cfg.order!r}: choose one of {', '.join(ecot.ORDERS)}")
        self.enc = D.Encoder(tokenizer, ecot.ORDERS[cfg.order], cfg.gripper_points)
        self.batcher = D.Batcher(renumber(train), self.enc, cfg.batch_size, cfg.seed,
                                 cfg.stale_prob, shift_px=cfg.shift_px, brightness=cfg.brightness,
                                 shift_labels=cfg.shift_labels, side_flip=cfg.side_flip,
                                 side_flip_full=cfg.side_flip_full,
                                 action_stats=next(iter(stats.values()))["action"])
        self.val = renumber(val)
        heads = max(1, cfg.hidden // 64)
        proprio = {}
        if cfg.proprio:
            if not cfg.proprio_noise_m >= 0:
                raise ValueError(f"proprio_noise_m = {cfg.proprio_noise_m}: a noise std is >= 0 m")
            from agent.reasoner.proprio import OBSERVATION_STATE_DIMS as dims
            from .aux import state_norm  # over the same dims: the TCP's x, y, z and the opening
            mean, std = state_norm(train)
            proprio = {"proprio_dims": len(dims), "proprio_mean": tuple(mean.tolist()),
                       "proprio_std": tuple(std.tolist())}
            self.batcher.proprio_dims, self.batcher.proprio_noise_m = dims, cfg.proprio_noise_m
        self.model_cfg = replace(TwinConfig(), vocab_size=len(tokenizer), hidden=cfg.hidden,
                                 layers=cfg.layers, heads=heads, intermediate=4 * cfg.hidden,
                                 vision_stem=cfg.vision_stem, image_pos=cfg.image_pos,
                                 patch_px=32 if cfg.vision_stem == "conv" else 28, **proprio)
        self.model = TwinPolicy(self.model_cfg).train()
        self.aux, self.box_names, self._vision_out = None, [], {}
        self.box_order: list[str] = []    # the layout heads' listing order (data.object_order)
        self.heads_from: Path | None = None  # a frozen tower's checkpoint whose heads it keeps
        self.last_aux: dict[str, float] = {}  # the last step's auxiliary losses (aux.AuxHeads)
        for key in ("box_weight", "state_weight", "point_weight"):
            if not getattr(cfg, key) >= 0:
                raise ValueError(f"{key} = {getattr(cfg, key)}: a loss weight is >= 0 (0: off)")
        any_aux = cfg.box_weight > 0 or cfg.state_weight > 0 or cfg.point_weight > 0
        if cfg.vision_only and not any_aux:
            raise ValueError("vision_only: the tower trains on the auxiliary heads alone; set "
                             "--box-weight, --point-weight or --state-weight > 0")
        if cfg.freeze_vision and any_aux and not cfg.vision_only:
            raise ValueError("freeze_vision: the auxiliary heads would train the fixed tower "
                             "beside the decoder; set --box-weight, --point-weight, "
                             "--state-weight to 0, or add --vision-only to train the heads "
                             "alone on it")
        if cfg.side_flip and (cfg.box_weight > 0 or cfg.point_weight > 0):
            raise ValueError("side_flip with the box or point heads: a flipped box is not the "
                             "image's; train the tower apart (--freeze-vision)")
        if any_aux:
            self._init_aux(train)
        self.init_parts: list[str] = []
        self.number_tokens = 0  # number tokens given their value's waves (number_embed)
        if cfg.init_from:
            self._init_from(cfg.init_from)
        if not cfg.side_weight > 0:
            raise ValueError(f"side_weight = {cfg.side_weight}: a loss weight is > 0 (1: as "
                             "every other trace token)")
        self.side_ids = D.side_token_ids(tokenizer) if cfg.side_weight != 1.0 else ()
        if not cfg.relation_weight > 0:
            raise ValueError(f"relation_weight = {cfg.relation_weight}: a loss weight is > 0 "
                             "(1: as every other trace token)")
        self.relation_ids = D.relation_token_ids(tokenizer) if cfg.relation_weight != 1.0 else ()
        if not cfg.number_embed >= 0:
            raise ValueError(f"number_embed = {cfg.number_embed}: a scale is >= 0 (0: off)")
        if cfg.number_embed > 0:
            self._add_number_waves(cfg.number_embed)
        if not cfg.number_sigma_px >= 0:
            raise ValueError(f"number_sigma_px = {cfg.number_sigma_px}: a width is >= 0 px "
                             "(0: off)")
        self.numbers = number_targets(tokenizer, cfg.number_sigma_px) \
            if cfg.number_sigma_px > 0 else None
        if cfg.freeze_vision:
            if "vision" not in self.init_parts:  # a fresh tower held fixed: random features
                raise ValueError(
                    "freeze_vision: the vision tower would stay as it starts, and "
                    + (f"--init-from {cfg.init_from} has none of this run's shape (its "
                       f"--vision-stem is not {cfg.vision_stem!r}?); pass its --vision-stem"
                       if cfg.init_from else "no --init-from gives one: pass a trained tower's "
                       "checkpoint"))
            self.model.vision.requires_grad_(False)
        params = [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]
        if self.aux is not None:
            params += [(f"aux.{n}", p) for n, p in self.aux.named_parameters()]
        decay = [p for n, p in params if p.ndim >= 2]
        no_decay = [p for n, p in params if p.ndim < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                      {"params": no_decay, "weight_decay": 0.0}],
                                     lr=cfg.lr, betas=(0.9, 0.95), fused=False)
        self.step = 0
        self.n_train_steps = len(self.batcher.steps)

    def _init_aux(self, train) -> None:
        from .aux import GRIPPER_CLASS, STATE_DIMS, AuxHeads, state_norm
        for key in ("box_weight", "point_weight"):
            if getattr(self.cfg, key) > 0 and self.cfg.shift_px and not self.cfg.shift_labels:
                raise ValueError(f"{key} > 0 with shift_px > 0: the boxes are the unshifted "
                                 "image's; set one of them to 0, or move the labels with the "
                                 "image (--shift-labels)")
        grid = self.model_cfg.image_size_px // self.model_cfg.patch_px
        classes, mean, std = None, None, None
        if self.cfg.box_weight > 0 or self.cfg.point_weight > 0:
            self.box_names = D.object_names(train) + [GRIPPER_CLASS]
            self.box_order = D.object_order(train)
            if len(self.box_names) == 1:
                raise ValueError("box_weight or point_weight > 0, but no VISIBLE OBJECTS box in "
                                 "the demonstrations")
            classes = {n: i + 1 for i, n in enumerate(self.box_names)}
        if self.cfg.state_weight > 0:
            mean, std = state_norm(train)
        self.batcher.targets = D.AuxTargets(classes, grid, (classes or {}).get(GRIPPER_CLASS, 0),
                                            STATE_DIMS, mean, std, self.cfg.point_weight > 0)
        self.aux = AuxHeads(self.model_cfg.num_patch_tokens, self.model_cfg.vision_width,
                            len(self.box_names), self.cfg.state_weight > 0,
                            points=self.cfg.point_weight > 0, box=self.cfg.box_weight > 0)
        self.model.vision.register_forward_hook(
            lambda _m, _i, out: self._vision_out.__setitem__("tokens", out))

    def aux_losses(self, batch):
        """(the weighted sum of the auxiliary losses, each as a float) on the last vision
        forward."""
        parts = self.aux.losses(self._vision_out.pop("tokens"), batch)
        total = sum(w * parts[k] for k, w in (("box_loss", self.cfg.box_weight),
                                              ("point_loss", self.cfg.point_weight),
                                              ("state_loss", self.cfg.state_weight)) if k in parts)
        return total, {k: float(v.detach()) if hasattr(v, "detach") else v
                       for k, v in parts.items()}

    def _init_from(self, ckpt_dir: str) -> None:
        """The decoder's weights from a twin checkpoint (same tokenizer and decoder shape), and
        its vision tower and projector too when their shape is this run's (same stem and
        widths); otherwise those start fresh."""
        from agent.reasoner.models.twin import TwinPolicy
        src = TwinPolicy.load(ckpt_dir)
        mine, theirs = self.model.llm.state_dict(), src.llm.state_dict()
        bad = [k for k in mine if k not in theirs or theirs[k].shape != mine[k].shape]
        if bad:
            raise ValueError(f"--init-from {ckpt_dir}: its decoder does not match this run's "
                             f"(--hidden/--layers or the tokenizer differ; first mismatch {bad[0]})")
        self.model.llm.load_state_dict(theirs)
        self.init_parts = ["decoder"]
        for part in ("vision", "projector", "proprio"):
            if getattr(self.model, part) is None or getattr(src, part) is None:
                continue  # a policy without proprioception on one side: it starts fresh
            a, b = getattr(self.model, part).state_dict(), getattr(src, part).state_dict()
            if a.keys() == b.keys() and all(a[k].shape == b[k].shape for k in a):
                getattr(self.model, part).load_state_dict(b)
                self.init_parts.append(part)
        if self.model.image_pos is not None and src.image_pos is not None:
            self.model.image_pos.data.copy_(src.image_pos.data)
            self.init_parts.append("image_pos")
        from agent.reasoner.models.heads import HEADS_FILE
        has_heads = "vision" in self.init_parts and (Path(ckpt_dir) / HEADS_FILE).is_file()
        if self.cfg.freeze_vision and has_heads:
            self.heads_from = Path(ckpt_dir)  # the tower does not change: its heads still read it
            self.init_parts.append("layout heads")
        if has_heads and self.aux is not None:
            # The heads alone on the fixed tower, or the tower trained on with its heads (fresh
            # heads would pull a trained tower about while they learn): they start from these.
            self._aux_from_heads(Path(ckpt_dir))

    def _aux_from_heads(self, ckpt_dir: Path) -> None:
        """The auxiliary heads that a checkpoint's layout heads have (same classes and shape)
        start from them; the rest (a head added since) start fresh."""
        from agent.reasoner.models.heads import LayoutHeads
        src = LayoutHeads.load(ckpt_dir)
        if src is None or src.heads.classes != self.box_names:
            return
        for part in LayoutHeads.PARTS:
            mine, theirs = getattr(self.aux, part, None), getattr(src.heads, part, None)
            if mine is not None and theirs is not None and \
                    mine.weight.shape == theirs.weight.shape:
                mine.load_state_dict(theirs.state_dict())
                self.init_parts.append(f"{part} head")

    def _add_number_waves(self, scale: float) -> None:
        """Adds to each number token's embedding row (`number_token_values`: "156" and "Ġ156")
        the sines and cosines of its value (`value_waves` over 0..255, half the width),
        `scale` times the mean norm of those rows. On --resume the saved weights replace it."""
        import torch
        from agent.reasoner.models.twin import value_waves
        from agent.reasoner.tokenizer import number_token_values
        values = number_token_values(self.tok, D.BOX_IMAGE_PX)  # the boxes' pixel frame
        if not values:
            raise ValueError("number_embed: the tokenizer has no number tokens; set it to 0")
        ids = torch.tensor(list(values))
        n_freq = self.model_cfg.hidden // 4
        waves = value_waves(torch.tensor(list(values.values())), n_freq, D.BOX_IMAGE_PX)
        waves = waves / math.sqrt(n_freq)
        emb = self.model.llm.get_input_embeddings().weight
        with torch.no_grad():
            norm = emb[ids].norm(dim=1).mean()
            emb[ids, :waves.shape[1]] += scale * norm * waves.to(emb.dtype)
        self.number_tokens = len(values)

    @property
    def n_params(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    # -- checkpoints ---------------------------------------------------------------------

    def save_state(self) -> None:
        import torch
        state = {"model": self.model.state_dict(), "opt": self.opt.state_dict(), "step": self.step,
                 "batcher": self.batcher.state(), "torch_rng": torch.get_rng_state(),
                 "py_rng": random.getstate(), "np_rng": np.random.get_state(),
                 "config": asdict(self.cfg)}
        if self.aux is not None:
            state["aux"], state["box_names"] = self.aux.state_dict(), self.box_names
        tmp = self.out / "state.pt.tmp"
        torch.save(state, tmp)
        os.replace(tmp, self.out / "state.pt")

    def load_state(self) -> bool:
        import torch
        path = self.out / "state.pt"
        if not path.exists():
            return False
        state = torch.load(path, weights_only=False)
        first_order = state.get("config", {}).get("order", "bridge")
        if first_order != self.cfg.order:
            raise ValueError(f"{path}: that run trains the {first_order!r} order, this one "
                             f"{self.cfg.order!r}; resume with --order {first_order}")
        first_points = state.get("config", {}).get("gripper_points", 0)
        if first_points != self.cfg.gripper_points:
            raise ValueError(f"{path}: that run keeps {first_points or 'all'} of GRIPPER "
                             f"POSITION's points, this one {self.cfg.gripper_points or 'all'}; "
                             f"resume with --gripper-points {first_points}")
        self.model.load_state_dict(state["model"])
        mine = sorted(self.aux.state_dict()) if self.aux is not None else []
        if sorted(state.get("aux", {})) != mine or state.get("box_names", []) != self.box_names:
            raise ValueError(f"{path}: its auxiliary heads differ from this run's (resume with "
                             "the same --data, --box-weight, --point-weight and --state-weight "
                             "as the first start)")
        if self.aux is not None:
            self.aux.load_state_dict(state["aux"])
        self.opt.load_state_dict(state["opt"])
        self.step = int(state["step"])
        self.batcher.set_state(state["batcher"])
        torch.set_rng_state(state["torch_rng"])
        random.setstate(state["py_rng"])
        np.random.set_state(state["np_rng"])
        return True

    def export(self, dest: Path | None = None) -> Path:
        """The weights in the twin checkpoint layout, written aside and renamed in."""
        dest = Path(dest or self.out / "export")
        tmp = dest.with_name(dest.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        self.model.eval()
        self.model.save(tmp, tokenizer=self.tok, stats=self.stats)
        self.model.train()
        meta = json.loads((tmp / "config.json").read_text())
        meta["order"] = self.cfg.order  # the reasoner writes the trace in this order (models/load.py)
        if self.cfg.gripper_points:  # and GRIPPER POSITION with this many points
            meta["gripper_points"] = self.cfg.gripper_points
        if D.position_only_data(self.cfg.data):  # `policy.rotation: auto` holds its orientation
            meta["position_only"] = True
        meta["training"] = {"steps": self.step, "seed": self.cfg.seed, "data": self.cfg.data,
                            "batch_size": self.cfg.batch_size, "train_steps_in_data": self.n_train_steps}
        (tmp / "config.json").write_text(json.dumps(meta, indent=2))
        self._export_heads(tmp)
        old = dest.with_name(dest.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        if dest.exists():
            dest.rename(old)
        tmp.rename(dest)
        shutil.rmtree(old, ignore_errors=True)
        return dest

    def _export_heads(self, dest: Path) -> None:
        """The layout heads into an export: this run's box, point, extent and near heads, or
        the frozen tower's checkpoint's (agent/reasoner/models/heads.py)."""
        from agent.reasoner.models.heads import HEADS_FILE
        from .aux import export_heads
        if self.aux is not None:
            grid = self.model_cfg.image_size_px // self.model_cfg.patch_px
            if export_heads(self.aux, self.box_names, grid, self.box_order, dest):
                return
        if self.heads_from is not None:
            shutil.copy2(self.heads_from / HEADS_FILE, dest / HEADS_FILE)
            meta = json.loads((dest / "config.json").read_text())
            meta["heads"] = json.loads((self.heads_from / "config.json").read_text())["heads"]
            (dest / "config.json").write_text(json.dumps(meta, indent=2))

    # -- one step --------------------------------------------------------------------------

    def train_step(self):
        import torch
        for group in self.opt.param_groups:
            group["lr"] = lr_at(self.cfg, self.step)
        batch = self.batcher.sample()
        self.last_aux = {}
        if self.cfg.vision_only:
            loss, sums, counts, tokens = self.vision_losses(batch)
            total = loss
        else:
            loss, sums, counts, tokens = losses(self.model, batch, self.cfg.action_weight,
                                                self.cfg.bf16, self.side_ids,
                                                self.cfg.side_weight, self.numbers,
                                                self.relation_ids, self.cfg.relation_weight)
            total = loss
            if self.aux is not None:
                extra, self.last_aux = self.aux_losses(batch)
                total = loss + extra
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        params = [p for g in self.opt.param_groups for p in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        self.opt.step()
        self.step += 1
        return float(loss.detach()), sums, counts, tokens

    def vision_losses(self, batch):
        """`losses`' tuple for a vision-only step: the auxiliary heads' weighted sum as the
        loss (each part in `last_aux`), no trace groups, the image tokens as the tokens run."""
        import torch
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.cfg.bf16):
            self.model.vision(batch["pixel_values"])  # the hook keeps the tokens
        loss, self.last_aux = self.aux_losses(batch)
        zeros = torch.zeros(len(D.GROUPS))
        return loss, zeros, zeros.clone(), \
            self.model_cfg.num_patch_tokens * batch["pixel_values"].shape[0]

    def validate(self, max_items: int = 64) -> dict:
        import torch
        steps = [s for ep in self.val for s in ep]
        if not steps:
            return {}
        rng = np.random.default_rng(self.cfg.seed + 11)  # the same items every time
        pick = [steps[i] for i in rng.choice(len(steps), min(max_items, len(steps)), replace=False)]
        sums, counts, total, n = torch.zeros(len(D.GROUPS)), torch.zeros(len(D.GROUPS)), 0.0, 0
        aux: list[dict] = []
        self.model.eval()
        with torch.no_grad():
            for i in range(0, len(pick), self.cfg.batch_size):
                batch = D.collate(self.enc, [(s, None) for s in pick[i:i + self.cfg.batch_size]],
                                  None, self.batcher.targets, self.batcher.proprio_dims)
                if self.cfg.vision_only:
                    loss, s, c, _ = self.vision_losses(batch)
                    aux.append(self.last_aux)
                else:
                    loss, s, c, _ = losses(self.model, batch, self.cfg.action_weight,
                                           self.cfg.bf16)
                    if self.aux is not None:
                        aux.append(self.aux_losses(batch)[1])
                sums += s
                counts += c
                total, n = total + float(loss), n + 1
        self.model.train()
        self.last_aux = {}
        out = {"val_loss": round(total / n, 4), "val_loss_by_tag": by_tag(sums, counts)}
        for key in (aux[0] if aux else {}):
            out[f"val_{key}"] = round(float(np.mean([a[key] for a in aux])), 4)
        return out
