"""GPU check: ecot vs fast vs fast-async on a random 7B-shaped OpenVLA-style model (bf16).

    python -m agent.reasoner.gpu_check            # one CUDA GPU, torch + transformers, no vLLM
    python -m agent.reasoner.gpu_check --tiny     # CPU smoke test of the same script

Builds the model in memory (no checkpoint, no hub): a ViT stand-in for the fused DINOv2+SigLIP
featurizer (256 patch tokens, 2176 wide) -> OpenVLA's 3-layer GELU projector -> a Llama-2-7B-shaped
decoder (hidden 4096, 32 layers, 32 heads, MLP 11008, vocab 32064). Step lengths are forced to
ECoT's real ones, so the latencies are those of real traces. Prints latency per mode and the
ratios to `ecot` (paper, 7B on one GPU: 4997 / 2156 / 686 ms: 2.3x and 7.3x). Typical run on an
H100: well under 8 minutes (model build ~1 min, then 3 modes x (1 + --steps) control steps).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np

SHAPES = {
    # decoder: hidden, layers, heads, mlp, vocab; vision: width, layers, tokens, out width
    "7b": dict(hidden=4096, layers=32, heads=32, mlp=11008, vocab=32064,
               v_width=1024, v_layers=2, v_tokens=256, v_out=2176),
    "tiny": dict(hidden=256, layers=4, heads=4, mlp=1024, vocab=2048,
                 v_width=192, v_layers=1, v_tokens=64, v_out=384),
}


@dataclass(frozen=True)
class CheckConfig:
    shape: str = "7b"
    device: str = "cuda"
    steps: int = 4
    modes: tuple[str, ...] = ("ecot", "fast", "fast-async")
    engine: str = "transformers"   # or "transformers-cb" (transformers' own continuous batching)


def build_policy(cfg: CheckConfig):
    import torch
    from transformers import LlamaConfig

    from .actions import ActionTokenizer
    from .models.base import PolicyModel, wrap_embeddings
    from .tokenizer import build_tokenizer, tag_token_ids
    s = SHAPES[cfg.shape]
    dtype = torch.bfloat16 if cfg.device == "cuda" else torch.float32
    torch.manual_seed(0)
    lcfg = LlamaConfig(vocab_size=s["vocab"], hidden_size=s["hidden"], intermediate_size=s["mlp"],
                       num_hidden_layers=s["layers"], num_attention_heads=s["heads"],
                       num_key_value_heads=s["heads"], max_position_embeddings=2048,
                       bos_token_id=1, eos_token_id=2, pad_token_id=0, initializer_range=0.02)
    default = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # build in bf16 directly: 14 GB, not 28 GB of fp32 first
    try:
        with torch.device(cfg.device):
            lm, vision, blocks, widen, proj = _modules(s, lcfg, cfg.shape)
    finally:
        torch.set_default_dtype(default)
    for m in (lm, vision, blocks, widen, proj):
        m.eval()

    @torch.no_grad()
    def encoder(rgb, proprio=None):
        x = torch.as_tensor(rgb, device=cfg.device).permute(2, 0, 1)[None].to(dtype) / 127.5 - 1
        return proj(widen(blocks(vision(x).transpose(1, 2))))[0]

    tok = build_tokenizer()
    policy = PolicyModel(name=f"random-{cfg.shape}", layout="twin", lm=lm, tokenizer=tok,
                         actions=ActionTokenizer(32000 if cfg.shape == "7b" else len(tok)),
                         stats=None, num_image_tokens=s["v_tokens"], encoder=encoder,
                         ckpt_dir=None, random_init=True)
    policy.images = wrap_embeddings(lm, s["v_tokens"])
    policy.tag_ids = tag_token_ids(tok)
    return policy


def _modules(s: dict, lcfg, shape: str):
    from torch import nn
    from transformers import LlamaForCausalLM
    lm = LlamaForCausalLM(lcfg)
    patch = 224 // int(s["v_tokens"] ** 0.5)
    layer = nn.TransformerEncoderLayer(s["v_width"], 16 if shape == "7b" else 4, 4 * s["v_width"],
                                       batch_first=True, norm_first=True)
    vision = nn.Sequential(nn.Conv2d(3, s["v_width"], patch, stride=patch), nn.Flatten(2))
    blocks = nn.TransformerEncoder(layer, s["v_layers"], enable_nested_tensor=False)
    widen = nn.Linear(s["v_width"], s["v_out"])
    proj = nn.Sequential(nn.Linear(s["v_out"], 2 * s["hidden"]), nn.GELU(),
                         nn.Linear(2 * s["hidden"], s["hidden"]), nn.GELU(),
                         nn.Linear(s["hidden"], s["hidden"]))
    return lm, vision, blocks, widen, proj


def run_check(cfg: CheckConfig) -> dict:
    from .benchframes import synthetic
    from .budget import Budget
    from .engines import make_engine
    from .schedulers import Observation, make_scheduler
    t0 = time.monotonic()
    policy = build_policy(cfg)
    built_s = time.monotonic() - t0
    gpu = cfg.device == "cuda"
    if cfg.engine == "transformers-cb":
        opts = dict(num_blocks=512 if gpu else 256, page_size=32,
                    max_batch_tokens=4096 if gpu else 2048)
    else:  # the KV pool: 10 rows of 1024 positions (7B bf16: 5.4 GB)
        opts = dict(max_rows=10, max_len=1024)
    engine = make_engine(cfg.engine, policy, **opts)
    frames = synthetic(cfg.steps + 1)
    out = {"shape": cfg.shape, "device": cfg.device, "engine": cfg.engine, "build_s": round(built_s, 1), "modes": {}}
    try:
        for mode in cfg.modes:
            sched = make_scheduler(mode, engine, Budget())
            lat = []
            for t, f in enumerate(frames):
                d = sched.step(Observation(f, "put the red block in the blue bowl", t))
                if t > 0:  # step 0 is the bootstrap trace of the fast modes
                    lat.append(d.latency_ms)
            if hasattr(sched, "drain"):
                sched.drain(timeout_s=120)
            out["modes"][mode] = {"mean_ms": float(np.mean(lat)), "std_ms": float(np.std(lat)),
                                  "tokens_generated": d.tokens_generated}
            print(f"{mode:<11} {np.mean(lat):9.0f} ± {np.std(lat):5.0f} ms", flush=True)
    finally:
        engine.close()
    ref = out["modes"]["ecot"]["mean_ms"]
    for r in out["modes"].values():
        r["speedup_vs_ecot"] = ref / r["mean_ms"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="a tiny model on CPU (smoke test)")
    p.add_argument("--steps", type=int, default=4, help="timed control steps per mode")
    p.add_argument("--engine", default="transformers", choices=("transformers", "transformers-cb"))
    args = p.parse_args(argv)
    cfg = CheckConfig(shape="tiny" if args.tiny else "7b", device="cpu" if args.tiny else "cuda",
                      steps=args.steps, engine=args.engine)
    if cfg.device == "cuda":
        import torch
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA device: run with --tiny for the CPU smoke test")
        print(f"device: {torch.cuda.get_device_name(0)}", flush=True)
    out = run_check(cfg)
    print(json.dumps(out, indent=2))
    for mode, r in out["modes"].items():
        print(f"{mode}: {r['mean_ms']:.0f} ms/step, {r['speedup_vs_ecot']:.2f}x vs ecot")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
