"""The twin policy: a small ViT -> MLP projector -> Llama decoder, the OpenVLA shape in miniature.

Trainable: `forward(input_ids, pixel_values, attention_mask, labels)` inserts the image patches
after BOS (as OpenVLA does) and returns logits and, with labels, the loss (image positions and
-100 labels are ignored). A checkpoint is one directory:

    config.json                 {"model_type": "ecot-twin", "twin": TwinConfig fields, ...}
    vision.safetensors          vision.* and projector.* weights
    llm/config.json, llm/model.safetensors   a standard HF Llama (vLLM loads it as is)
    tokenizer.json, tokenizer_config.json, special_tokens_map.json
    dataset_statistics.json     OpenVLA layout, key "twin"
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..proprio import PROPRIO_NAMES

IMAGE_MEAN, IMAGE_STD = 0.5, 0.5


@dataclass(frozen=True)
class TwinConfig:
    image_size_px: int = 224
    patch_px: int = 28            # 8 x 8 = 64 image tokens ("conv": 32, 7 x 7 = 49)
    vision_stem: str = "patch"    # "patch": one linear patch embedding; "conv": a small CNN
    vision_width: int = 192
    vision_layers: int = 2
    vision_heads: int = 3
    hidden: int = 256             # decoder width; head_dim = hidden / heads = 64 (vLLM CPU needs 64)
    layers: int = 4
    heads: int = 4
    intermediate: int = 1024
    vocab_size: int = 2048
    max_positions: int = 1024
    tie_embeddings: bool = True
    init_std: float = 0.02
    # Proprioception (0: none, as OpenVLA): the arm's measured TCP x, y, z (m, base frame) and
    # the hand's opening (0..1, 1 = open), standardised with these, enter the decoder as one
    # more embedding after the image's (`PROPRIO_NAMES`).
    proprio_dims: int = 0
    proprio_mean: tuple[float, ...] = ()
    proprio_std: tuple[float, ...] = ()
    # A learned embedding of each image token's place on the grid, added to the projector's
    # output (session 11). Under the decoder's rotary positions an attended token's value
    # carries no place, and a linear probe reads the column from the tower's features no
    # better than chance; this gives the decoder where each patch is (VISIBLE OBJECTS' numbers,
    # the object's side). Off in the checkpoints before it.
    image_pos: bool = False

    def __post_init__(self):
        for key in ("proprio_mean", "proprio_std"):  # a JSON list -> a tuple
            object.__setattr__(self, key, tuple(float(v) for v in getattr(self, key)))
        if self.proprio_dims not in (0, len(PROPRIO_NAMES)):
            raise ValueError(f"proprio_dims {self.proprio_dims}: 0 (none) or "
                             f"{len(PROPRIO_NAMES)} ({', '.join(PROPRIO_NAMES)})")
        if self.proprio_dims and not (len(self.proprio_mean) == len(self.proprio_std)
                                      == self.proprio_dims and min(self.proprio_std) > 0):
            raise ValueError(f"proprio_dims {self.proprio_dims} needs proprio_mean and "
                             f"proprio_std of that length (std > 0), got {self.proprio_mean} "
                             f"and {self.proprio_std}")
        if self.vision_stem not in VISION_STEMS:
            raise ValueError(f"vision_stem {self.vision_stem!r}: one of {sorted(VISION_STEMS)}")
        if self.vision_stem == "conv" and self.patch_px != ConvStem.STRIDE_PX:
            raise ValueError(f"vision_stem 'conv' downsamples by {ConvStem.STRIDE_PX}: "
                             f"set patch_px to {ConvStem.STRIDE_PX}, not {self.patch_px}")
        if self.image_size_px % self.patch_px:
            raise ValueError(f"image_size_px {self.image_size_px} is not a multiple of "
                             f"patch_px {self.patch_px}")

    @property
    def num_patch_tokens(self) -> int:
        """The vision tower's tokens."""
        return (self.image_size_px // self.patch_px) ** 2

    @property
    def num_image_tokens(self) -> int:
        """The decoder's embeddings after BOS: the patches', and the state's if any."""
        return self.num_patch_tokens + (1 if self.proprio_dims else 0)

    def llama_config(self):
        from transformers import LlamaConfig
        return LlamaConfig(vocab_size=self.vocab_size, hidden_size=self.hidden,
                           intermediate_size=self.intermediate, num_hidden_layers=self.layers,
                           num_attention_heads=self.heads, num_key_value_heads=self.heads,
                           max_position_embeddings=self.max_positions, bos_token_id=1,
                           eos_token_id=2, pad_token_id=0, tie_word_embeddings=self.tie_embeddings,
                           initializer_range=self.init_std, architectures=["LlamaForCausalLM"])


class ConvStem(nn.Module):
    """224 px -> 7 x 7 tokens through convolutions that keep small details (a 10 px cube, the
    fingers' gap): 4 px patches, two stride-2 3x3 convs (GroupNorm, GELU) to a 14 x 14 map, then
    each 2 x 2 block folded into one token and projected to the vision width."""

    STRIDE_PX = 32

    def __init__(self, width: int):
        super().__init__()

        def block(c_in, c_out, k, stride):
            return [nn.Conv2d(c_in, c_out, k, stride=stride, padding=(k - 1) // 2 if k > stride else 0),
                    nn.GroupNorm(8, c_out), nn.GELU()]

        self.body = nn.Sequential(*block(3, 48, 4, 4), *block(48, 96, 3, 2), *block(96, 128, 3, 2),
                                  nn.Conv2d(128, 128, 3, padding=1), nn.GELU(),
                                  nn.PixelUnshuffle(2), nn.Conv2d(4 * 128, width, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


VISION_STEMS = ("patch", "conv")


class TwinVision(nn.Module):
    """Patchify (or the conv stem) -> learned positions -> pre-norm transformer encoder ->
    LayerNorm."""

    def __init__(self, cfg: TwinConfig):
        super().__init__()
        self.patch = ConvStem(cfg.vision_width) if cfg.vision_stem == "conv" else \
            nn.Conv2d(3, cfg.vision_width, cfg.patch_px, stride=cfg.patch_px)
        self.pos = nn.Parameter(torch.randn(1, cfg.num_patch_tokens, cfg.vision_width) * 0.02)
        layer = nn.TransformerEncoderLayer(cfg.vision_width, cfg.vision_heads,
                                           4 * cfg.vision_width, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.vision_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.vision_width)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        x = self.patch(pixel_values).flatten(2).transpose(1, 2) + self.pos
        return self.norm(self.blocks(x))


class Projector(nn.Module):
    def __init__(self, vision_width: int, hidden: int):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(vision_width, hidden), nn.GELU(), nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ProprioEmbed(nn.Module):
    """The raw state [B, D] -> standardised (in fp32 whatever the weights' dtype: a bf16
    position is ~2 mm coarse) -> MLP -> [B, 1, hidden]: one decoder input."""

    def __init__(self, cfg: TwinConfig):
        super().__init__()
        self.mean, self.std = cfg.proprio_mean, cfg.proprio_std
        self.fc1, self.act = nn.Linear(cfg.proprio_dims, cfg.hidden), nn.GELU()
        self.fc2 = nn.Linear(cfg.hidden, cfg.hidden)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        mean, std = (torch.tensor(v, dtype=torch.float32, device=state.device)
                     for v in (self.mean, self.std))
        x = (state.float() - mean) / std
        return self.fc2(self.act(self.fc1(x.to(self.fc1.weight.dtype))))[:, None]


class TwinPolicy(nn.Module):
    def __init__(self, cfg: TwinConfig):
        super().__init__()
        from transformers import LlamaForCausalLM
        self.cfg = cfg
        self.vision = TwinVision(cfg)
        self.projector = Projector(cfg.vision_width, cfg.hidden)
        self.proprio = ProprioEmbed(cfg) if cfg.proprio_dims else None
        self.image_pos = nn.Parameter(grid_embedding(cfg)) if cfg.image_pos else None
        self.llm = LlamaForCausalLM(cfg.llama_config())

    def image_embeds(self, pixel_values: torch.Tensor, proprio=None) -> torch.Tensor:
        """[B, 3, 224, 224] normalised pixels (and [B, D] raw proprioception, for a policy that
        takes it) -> [B, num_image_tokens, hidden] decoder inputs."""
        return self.embeds_of(self.vision(pixel_values), proprio)

    def embeds_of(self, vision_tokens: torch.Tensor, proprio=None) -> torch.Tensor:
        """`image_embeds` from the vision tower's output ([B, patches, width]), for a caller that
        also reads that output (the layout heads)."""
        img = self.project(vision_tokens)
        if self.proprio is None:
            return img
        if proprio is None:
            raise ValueError(f"this twin policy takes the arm's state ({', '.join(PROPRIO_NAMES)}) "
                             "with each image; none was given")
        state = torch.as_tensor(proprio, dtype=torch.float32, device=img.device).reshape(
            img.shape[0], self.cfg.proprio_dims)
        return torch.cat([img, self.proprio(state).to(img.dtype)], dim=1)

    def project(self, tower: torch.Tensor) -> torch.Tensor:
        """The vision tower's tokens [B, patches, vision_width] -> the patches' decoder inputs
        [B, patches, hidden]: the projector, plus the grid embedding where `image_pos`."""
        img = self.projector(tower)
        if self.image_pos is not None:
            img = img + self.image_pos.to(img.dtype)
        return img

    def inputs_embeds(self, input_ids, pixel_values, proprio=None) -> torch.Tensor:
        """The decoder's input: BOS, the image's embeddings, then the rest of `input_ids`."""
        emb = self.llm.get_input_embeddings()(input_ids)
        img = self.image_embeds(pixel_values.to(emb.dtype), proprio)
        return torch.cat([emb[:, :1], img, emb[:, 1:]], dim=1)

    def forward(self, input_ids, pixel_values, attention_mask=None, labels=None, proprio=None):
        embeds = self.inputs_embeds(input_ids, pixel_values, proprio)
        n_img = self.cfg.num_image_tokens
        if attention_mask is not None:
            ones = attention_mask.new_ones(attention_mask.shape[0], n_img)
            attention_mask = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], dim=1)
        if labels is not None:
            ignore = labels.new_full((labels.shape[0], n_img), -100)
            labels = torch.cat([labels[:, :1], ignore, labels[:, 1:]], dim=1)
        return self.llm(inputs_embeds=embeds, attention_mask=attention_mask, labels=labels)

    # -- persistence ------------------------------------------------------------------------

    def save(self, out_dir: str | Path, tokenizer=None, stats: dict | None = None,
             order: str = "bridge") -> Path:
        from safetensors.torch import save_file
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        meta = {"model_type": "ecot-twin", "format_version": 1, "order": order,
                "twin": asdict(self.cfg)}
        (out / "config.json").write_text(json.dumps(meta, indent=2))
        vis = {f"vision.{k}": v for k, v in self.vision.state_dict().items()}
        vis.update({f"projector.{k}": v for k, v in self.projector.state_dict().items()})
        if self.proprio is not None:
            vis.update({f"proprio.{k}": v for k, v in self.proprio.state_dict().items()})
        if self.image_pos is not None:
            vis["image_pos"] = self.image_pos.detach()
        save_file({k: v.contiguous() for k, v in vis.items()}, str(out / "vision.safetensors"))
        self.llm.save_pretrained(out / "llm", safe_serialization=True)
        if tokenizer is not None:
            tokenizer.save_pretrained(out)
        if stats is not None:
            (out / "dataset_statistics.json").write_text(json.dumps(stats, indent=2))
        return out

    @classmethod
    def load(cls, ckpt_dir: str | Path, dtype: torch.dtype = torch.float32) -> "TwinPolicy":
        from safetensors.torch import load_file
        from transformers import LlamaForCausalLM
        d = Path(ckpt_dir)
        meta = json.loads((d / "config.json").read_text())
        if meta.get("model_type") != "ecot-twin":
            raise ValueError(f"{d}: not an ecot-twin checkpoint (model_type {meta.get('model_type')!r})")
        model = cls(TwinConfig(**meta["twin"]))
        state = load_file(str(d / "vision.safetensors"))
        model.vision.load_state_dict({k[7:]: v for k, v in state.items() if k.startswith("vision.")})
        model.projector.load_state_dict({k[10:]: v for k, v in state.items()
                                         if k.startswith("projector.")})
        if model.proprio is not None:
            model.proprio.load_state_dict({k[8:]: v for k, v in state.items()
                                           if k.startswith("proprio.")})
        if model.image_pos is not None:
            if "image_pos" not in state:
                raise ValueError(f"{d}: config.json says image_pos, vision.safetensors has none")
            model.image_pos.data.copy_(state["image_pos"])
        model.llm = LlamaForCausalLM.from_pretrained(d / "llm", local_files_only=True, dtype=dtype)
        return model.to(dtype).eval()


def value_waves(values: torch.Tensor, n_freq: int, span: int) -> torch.Tensor:
    """[n] integers in [0, span) -> [n, 2 * n_freq]: sines and cosines of `value * pi * f` at
    geometric frequencies f from 1 down to 1 / (2 * span), so the slowest sine rises steadily
    over the span (an order a linear map reads) and the fast ones tell neighbours apart."""
    freq = torch.pow(torch.tensor(span * 2.0), -torch.arange(n_freq) / max(1, n_freq - 1))
    a = values.reshape(-1, 1).float() * freq * math.pi
    return torch.cat([a.sin(), a.cos()], dim=1)


def grid_embedding(cfg: TwinConfig, scale: float = 0.5) -> torch.Tensor:
    """[1, patches, hidden]: the image grid's row and column as sines and cosines at
    geometric frequencies (half the width each), times `scale`: where `image_pos` starts."""
    side = cfg.image_size_px // cfg.patch_px
    quarter = cfg.hidden // 4
    rows, cols = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    emb = torch.cat([value_waves(rows, quarter, side), value_waves(cols, quarter, side)], dim=1)
    emb = torch.nn.functional.pad(emb, (0, cfg.hidden - emb.shape[1]))
    return (emb * scale)[None]


def preprocess(rgb_uint8, dtype=torch.float32) -> torch.Tensor:
    """HxWx3 uint8 (already 224x224) -> [1, 3, H, W] normalised."""
    if isinstance(rgb_uint8, np.ndarray) and not rgb_uint8.flags.writeable:
        rgb_uint8 = rgb_uint8.copy()  # a frame decoded from a bus buffer is read-only
    x = torch.as_tensor(rgb_uint8).permute(2, 0, 1).unsqueeze(0).to(dtype) / 255.0
    return (x - IMAGE_MEAN) / IMAGE_STD
