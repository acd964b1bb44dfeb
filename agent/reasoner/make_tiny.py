"""Tiny random checkpoints, one per layout, for tests and benchmarks.

    python -m agent.reasoner.make_tiny --layout twin --out DIR
    python -m agent.reasoner.make_tiny --layout openvla --out DIR
    python -m agent.reasoner.make_tiny --layout twin-proprio --out DIR   # takes the arm's state

All have the twin's sizes (decoder: hidden 256, 4 layers, 4 heads of 64, vocab 2048, ~4.7 M
parameters; 64 image tokens), the ECoT tokenizer, and a dataset_statistics.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import replace
from pathlib import Path

# Bridge-like action statistics (m and rad per step; gripper 0..1, not rescaled).
TINY_STATS = {"q01": [-0.03, -0.04, -0.03, -0.1, -0.1, -0.2, 0.0],
              "q99": [0.03, 0.04, 0.03, 0.1, 0.1, 0.2, 1.0],
              "mask": [True] * 6 + [False]}


def stats_json(key: str) -> dict:
    stats = dict(TINY_STATS, mean=[0.0] * 7, std=[0.01] * 7, min=TINY_STATS["q01"],
                 max=TINY_STATS["q99"])
    return {key: {"action": stats, "num_trajectories": 0, "num_transitions": 0}}


# A tiny twin with proprioception: a plausible TCP place and spread (m) and the hand's opening.
TINY_PROPRIO = {"proprio_dims": 4, "proprio_mean": (0.45, 0.0, 0.2, 0.7),
                "proprio_std": (0.1, 0.15, 0.1, 0.25)}


def make_twin(out: Path, seed: int = 0, init_std: float = 0.1, proprio: bool = False) -> Path:
    """`proprio`: the policy takes the arm's state with each image (`TINY_PROPRIO`)."""
    import torch
    from .models.twin import TwinConfig, TwinPolicy
    from .tokenizer import build_tokenizer
    torch.manual_seed(seed)
    tok = build_tokenizer()
    cfg = replace(TwinConfig(), vocab_size=len(tok), init_std=init_std,
                  **(TINY_PROPRIO if proprio else {}))
    model = TwinPolicy(cfg).eval()
    out = model.save(out, tokenizer=tok, stats=stats_json("twin"))
    _mark_random(out)
    return out


def make_openvla(out: Path, seed: int = 0, init_std: float = 0.1) -> Path:
    import torch
    from .models import remote
    from .models.twin import TwinConfig
    from .tokenizer import build_tokenizer
    torch.manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    src = Path(remote.__file__).parent
    for name in ("configuration_prismatic.py", "modeling_prismatic.py"):
        shutil.copy(src / name, out / name)
    tok = build_tokenizer()
    twin = replace(TwinConfig(), vocab_size=len(tok), init_std=init_std)
    text = twin.llama_config().to_dict()
    config = {"architectures": ["OpenVLAForActionPrediction"], "model_type": "openvla",
              "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                           "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
              "vision_backbone_id": "tiny-vit", "llm_backbone_id": "tiny-llama",
              "image_sizes": [224], "patch_px": twin.patch_px, "vision_width": twin.vision_width,
              "vision_layers": twin.vision_layers, "vision_heads": twin.vision_heads,
              "text_config": text, "n_action_bins": 256, "initializer_range": init_std,
              "torch_dtype": "float32", "random_init": True}
    (out / "config.json").write_text(json.dumps(config, indent=2))
    _save_openvla_weights(out, config)
    tok.save_pretrained(out)
    (out / "dataset_statistics.json").write_text(json.dumps(stats_json("bridge_orig"), indent=2))
    (out / "preprocessor_config.json").write_text(json.dumps(
        {"image_processor_type": "PrismaticImageProcessor", "means": [[0.5, 0.5, 0.5]],
         "stds": [[0.5, 0.5, 0.5]], "input_sizes": [[3, 224, 224]],
         "image_resize_strategy": "resize-naive"}, indent=2))
    return out


def _save_openvla_weights(out: Path, config: dict) -> None:
    from transformers.dynamic_module_utils import get_class_from_dynamic_module
    cls = get_class_from_dynamic_module("modeling_prismatic.OpenVLAForActionPrediction", str(out),
                                        local_files_only=True)
    cfg_cls = get_class_from_dynamic_module("configuration_prismatic.OpenVLAConfig", str(out),
                                            local_files_only=True)
    model = cls(cfg_cls(**{k: v for k, v in config.items() if k not in ("architectures",)}))
    model.save_pretrained(out, safe_serialization=True)
    # save_pretrained rewrites config.json: keep ours (auto_map, architectures) authoritative.
    (out / "config.json").write_text(json.dumps(config, indent=2))


def _mark_random(out: Path) -> None:
    """Random weights: the reasoner forces ECoT step lengths on such a checkpoint (budget.py)."""
    meta = json.loads((out / "config.json").read_text())
    meta["random_init"] = True
    (out / "config.json").write_text(json.dumps(meta, indent=2))


LAYOUTS = {"twin": make_twin, "openvla": make_openvla,
           "twin-proprio": lambda out, seed=0: make_twin(out, seed, proprio=True)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="twin")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    out = LAYOUTS[args.layout](Path(args.out), args.seed)
    size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
    print(f"{args.layout} checkpoint in {out} ({size_mb:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
