"""Teacher-forced action error of a checkpoint on recorded steps: the 7 action ids read off the
logits (argmax over the action bins, the ground-truth trace in the context), decoded and compared
with the label. `python -m agent.training.metrics --checkpoint DIR --data DIR [--episodes -8:]`"""

from __future__ import annotations

import argparse
import json

import numpy as np


def action_error(ckpt_dir: str, data_dir: str, indices: list[int], max_steps: int = 256,
                 batch_size: int = 16) -> dict:
    """{"l1_norm": mean L1 over the 6 normalised arm dims, "abs_m": mean |error| of dx, dy, dz
    in m, "gripper_acc": share of steps with the gripper on the right side of 0.5, "n": steps}."""
    import torch
    from transformers import PreTrainedTokenizerFast
    from agent.reasoner.actions import ActionTokenizer, load_stats
    from agent.reasoner.models.twin import TwinPolicy
    from . import data as D
    model = TwinPolicy.load(ckpt_dir).eval()
    tok = PreTrainedTokenizerFast.from_pretrained(ckpt_dir)
    enc, acts = D.Encoder(tok), ActionTokenizer(len(tok))
    stats = load_stats(f"{ckpt_dir}/dataset_statistics.json")
    episodes, _ = D.load_steps(data_dir, indices=indices)
    steps = [s for ep in episodes for s in ep]
    rng = np.random.default_rng(0)
    steps = [steps[i] for i in sorted(rng.choice(len(steps), min(max_steps, len(steps)), replace=False))]
    pred, true = [], []
    with torch.no_grad():
        for i in range(0, len(steps), batch_size):
            chunk = steps[i:i + batch_size]
            batch = D.collate(enc, [(s, None) for s in chunk])
            logits = model(batch["input_ids"], batch["pixel_values"], batch["attention_mask"]).logits
            n_img = logits.shape[1] - batch["input_ids"].shape[1]
            for b, s in enumerate(chunk):
                length = int(batch["attention_mask"][b].sum())
                # ids[length-8 .. length-2] are the 7 action ids; ids[j] is predicted at n_img + j - 1
                pos = [n_img + j - 1 for j in range(length - 8, length - 1)]
                sub = logits[b, pos][:, acts.first_id:acts.vocab_size]
                ids = (sub.argmax(-1) + acts.first_id).tolist()
                pred.append(acts.decode(ids))
                true.append(s.action_norm)
    pred, true = np.asarray(pred), np.asarray(true)
    un = lambda a: stats.unnormalize(a)
    return {"l1_norm": round(float(np.abs(pred[:, :6] - true[:, :6]).sum(1).mean()), 4),
            "abs_m": round(float(np.abs(un(pred)[:, :3] - un(true)[:, :3]).mean()), 5),
            "gripper_acc": round(float(np.mean((pred[:, 6] > 0.5) == (true[:, 6] > 0.5))), 3),
            "n": int(len(pred))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", default="-8:", help="python slice of episode indices, e.g. -8:")
    p.add_argument("--max-steps", type=int, default=256)
    args = p.parse_args(argv)
    lo, _, hi = args.episodes.partition(":")
    import pyarrow  # noqa: F401  (fail early without the dataset reader)
    from pathlib import Path
    n = len(list(Path(args.data).glob("data/chunk-*/episode_*.parquet")))
    idx = list(range(n))[slice(int(lo) if lo else None, int(hi) if hi else None)]
    print(json.dumps(action_error(args.checkpoint, args.data, idx, args.max_steps)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
