"""Loading a policy from a local directory: the twin layout or an OpenVLA/ECoT HF layout.

No hub access: HF_HUB_OFFLINE=1 and local_files_only everywhere; OpenVLA-layout directories run
their own model code (trust_remote_code from the directory itself).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from .. import ecot
from ..actions import ActionTokenizer, load_stats
from ..layouts import LABEL_PX
from ..tokenizer import tag_token_ids
from .base import PolicyModel, wrap_embeddings

DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "bfloat16": torch.bfloat16,
                                  "float16": torch.float16}


def offline() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


def layout_of(ckpt: Path) -> str:
    cfg = json.loads((ckpt / "config.json").read_text())
    if cfg.get("model_type") == "ecot-twin":
        return "twin"
    if "OpenVLAForActionPrediction" in cfg.get("architectures", []) or cfg.get("model_type") == "openvla":
        return "openvla"
    raise ValueError(f"{ckpt}: unknown checkpoint layout (model_type {cfg.get('model_type')!r})")


def load_policy(path: str | Path, dtype: str = "float32", device: str = "cpu",
                unnorm_key: str = "", quantize: str = "", layout_heads: bool = True,
                heads_shift_px: int = 0) -> PolicyModel:
    """The policy in directory `path`; `quantize`: "" | "int8" (CPU dynamic) | "bnb8" (GPU);
    `layout_heads`: a twin checkpoint's layout heads, where it has them, write VISIBLE OBJECTS
    and the gripper's first point (`PolicyModel.read_layout`); `heads_shift_px`: they read the
    frame and four copies moved this many pixels diagonally, their places averaged (layoutshift.py;
    0: the frame alone)."""
    offline()
    ckpt = Path(path)
    if not (ckpt / "config.json").is_file():
        raise FileNotFoundError(f"{ckpt}: no config.json; policy.model must be a checkpoint "
                                "directory (HF layout), `twin` or `tiny`")
    from ..layoutshift import shift_moves
    moves = shift_moves(heads_shift_px)  # the range checked before the weights load
    loader = LOADERS[layout_of(ckpt)]
    policy = loader(ckpt, DTYPES[dtype], device, quantize)
    if not layout_heads:
        policy.read_layout, policy.relate, policy.stage = None, None, None
    if len(moves) > 1:
        if policy.read_layout is None or policy.read_shifted is None:
            raise ValueError(f"policy.heads_shift_px {heads_shift_px}: {ckpt.name} has no layout "
                             "heads reading the frame (or policy.layout_heads is false); set it "
                             "to 0")
        policy.read_layout = policy.read_shifted(moves)
    stats_file = ckpt / "dataset_statistics.json"
    policy.stats = load_stats(stats_file, unnorm_key) if stats_file.is_file() else None
    policy.tag_ids = tag_token_ids(policy.tokenizer)
    policy.random_init = bool(json.loads((ckpt / "config.json").read_text()).get("random_init"))
    return policy


def _tokenizer(ckpt: Path, remote: bool = False):
    if not remote:  # the twin's own tokenizer: no model config to consult
        from transformers import PreTrainedTokenizerFast
        return PreTrainedTokenizerFast.from_pretrained(ckpt, local_files_only=True)
    from transformers import AutoTokenizer
    return AutoTokenizer.from_pretrained(ckpt, local_files_only=True, trust_remote_code=True)


def action_vocab_size(tok) -> int:
    """Where the 256 action ids end: the tokenizer's base vocabulary (OpenVLA: 32000, the model
    pads to 32064), or its full length when the bins are added tokens (the twin's `<act_i>`)."""
    return len(tok) if "<act_0>" in tok.get_vocab() else int(tok.vocab_size)


def twin_order(ckpt: str | Path) -> tuple[str, ...]:
    """The order of reasoning steps a twin checkpoint was trained on (its config.json's "order",
    written by the trainer; ECoT's Bridge order where it has none)."""
    meta = json.loads((Path(ckpt) / "config.json").read_text())
    return ecot.ORDERS[meta.get("order", "bridge")]


def twin_gripper_points(ckpt: str | Path) -> int:
    """GRIPPER POSITION's points a twin checkpoint was trained on (config.json's
    "gripper_points", written by the trainer; 0: the recorded path)."""
    return int(json.loads((Path(ckpt) / "config.json").read_text()).get("gripper_points", 0))


def twin_position_only(ckpt: str | Path) -> bool:
    """Whether a twin checkpoint's actions are position-only (config.json's "position_only",
    written by the trainer for `--no-turn` demonstrations): their rotation is untrained."""
    return bool(json.loads((Path(ckpt) / "config.json").read_text()).get("position_only", False))


def _load_twin(ckpt: Path, dtype, device, quantize) -> PolicyModel:
    from .twin import TwinPolicy, preprocess
    model = TwinPolicy.load(ckpt, dtype).to(device)
    lm = _quantize(model.llm, quantize)
    table = wrap_embeddings(lm, model.cfg.num_image_tokens)
    tok = _tokenizer(ckpt)

    last: dict = {}  # the last frame and its tower output: the encoder and the heads share one pass

    def tower(rgb: np.ndarray) -> torch.Tensor:
        if "rgb" not in last or not np.array_equal(last["rgb"], rgb):
            with torch.no_grad():
                last["tokens"] = model.vision(preprocess(rgb, dtype).to(device))
            last["rgb"] = np.array(rgb, copy=True)
        return last["tokens"]

    def encoder(rgb: np.ndarray, proprio=None) -> torch.Tensor:
        state = None if proprio is None else torch.tensor([proprio], dtype=torch.float32)
        return model.embeds_of(tower(rgb), state)[0]

    from .heads import LayoutHeads
    from .relation import RelationHead
    from .stage import StageHead
    heads = LayoutHeads.load(ckpt)
    # The relation and stage heads read the layout heads' boxes.
    relate = RelationHead.load(ckpt) if heads is not None else None
    stage = StageHead.load(ckpt) if heads is not None else None

    def read_layout(rgb: np.ndarray):
        return heads.read(tower(rgb)[0].cpu())

    def read_shifted(moves: list[tuple[int, int]]):
        """read_layout over the frame and its copies moved by `moves[1:]`, fused (layoutshift.py);
        the frame's own tokens are the encoder's (one tower pass for them)."""
        from ..layoutshift import fuse, shift_image

        def read(rgb: np.ndarray):
            copies = torch.cat([preprocess(shift_image(rgb, m), dtype) for m in moves[1:]])
            with torch.no_grad():
                tokens = model.vision(copies.to(device)).cpu()
            readings = [read_layout(rgb)] + [heads.read(t) for t in tokens]
            return fuse(readings, moves, LABEL_PX / rgb.shape[1])
        return read

    return PolicyModel(name=ckpt.name, layout="twin", lm=lm, tokenizer=tok,
                       actions=ActionTokenizer(action_vocab_size(tok)), stats=None,
                       num_image_tokens=model.cfg.num_image_tokens, encoder=encoder, ckpt_dir=ckpt,
                       order=twin_order(ckpt), images=table,
                       llm_dir=ckpt / "llm", proprio_dims=model.cfg.proprio_dims,
                       proprio_mean=model.cfg.proprio_mean,
                       read_layout=read_layout if heads is not None else None,
                       read_shifted=read_shifted if heads is not None else None,
                       gripper_points=twin_gripper_points(ckpt), relate=relate,
                       stage=stage, position_only=twin_position_only(ckpt))


def _load_openvla(ckpt: Path, dtype, device, quantize) -> PolicyModel:
    from transformers.dynamic_module_utils import get_class_from_dynamic_module
    cls = get_class_from_dynamic_module("modeling_prismatic.OpenVLAForActionPrediction", str(ckpt),
                                        local_files_only=True)
    kwargs = {"dtype": dtype, "local_files_only": True, "trust_remote_code": True}
    if quantize == "bnb8":
        from transformers import BitsAndBytesConfig
        kwargs["quantization_config"] = BitsAndBytesConfig(load_in_8bit=True)
    model = cls.from_pretrained(ckpt, **kwargs)
    if quantize != "bnb8":
        model = model.to(device)
    model.eval()
    lm = _quantize(model.language_model, quantize if quantize == "int8" else "")
    tok = _tokenizer(ckpt, remote=True)
    with torch.no_grad():
        probe = model.vision_backbone(_pixels(ckpt, np.zeros((224, 224, 3), np.uint8), dtype, device))
    n_img = probe.shape[1]
    table = wrap_embeddings(lm, n_img)

    def encoder(rgb: np.ndarray, proprio=None) -> torch.Tensor:  # OpenVLA: no proprioception
        return model.projector(model.vision_backbone(_pixels(ckpt, rgb, dtype, device)))[0]

    order = ecot.LIBERO_ORDER if "libero" in ckpt.name.lower() else ecot.BRIDGE_ORDER
    # OpenVLA: actions are the last 256 ids of the *tokenizer* (the model pads its vocabulary).
    return PolicyModel(name=ckpt.name, layout="openvla", lm=lm, tokenizer=tok,
                       actions=ActionTokenizer(action_vocab_size(tok)), stats=None, num_image_tokens=n_img,
                       encoder=encoder, ckpt_dir=ckpt, order=order, images=table)


def _pixels(ckpt: Path, rgb: np.ndarray, dtype, device) -> torch.Tensor:
    """OpenVLA's processor: per backbone, resize-naive 224 + that backbone's mean/std, stacked on
    channels (6 channels for the fused DINOv2 + SigLIP). Defaults to one backbone at 0.5/0.5."""
    pre = ckpt / "preprocessor_config.json"
    cfg = json.loads(pre.read_text()) if pre.is_file() else {}
    means = cfg.get("means", [[0.5, 0.5, 0.5]])
    stds = cfg.get("stds", [[0.5, 0.5, 0.5]])
    x = torch.as_tensor(rgb).permute(2, 0, 1).unsqueeze(0).float() / 255.0
    parts = [(x - torch.tensor(m).view(1, 3, 1, 1)) / torch.tensor(s).view(1, 3, 1, 1)
             for m, s in zip(means, stds)]
    return torch.cat(parts, dim=1).to(device=device, dtype=dtype)


def _quantize(lm, quantize: str):
    """int8 dynamic quantisation of the decoder's Linear layers (CPU); the head stays float."""
    if quantize == "bnb8":
        import logging
        logging.getLogger("ecot.reasoner").warning(
            "bitsandbytes 8-bit applies to OpenVLA-layout checkpoints; the twin runs unquantised")
    if quantize != "int8":
        return lm
    from torch import nn
    lm.model = torch.ao.quantization.quantize_dynamic(lm.model, {nn.Linear}, dtype=torch.qint8)
    return lm


LOADERS = {"twin": _load_twin, "openvla": _load_openvla}
