"""Fits a checkpoint's relation head (agent/reasoner/models/relation.py) on recorded labels.

    python -m agent.training.relation --data DIR[,DIR2...] --checkpoint CKPT [--steps 3000]

Every recorded step whose MOVE REASONING relates its subtask's object to the gripper ("The red
cube is in front of and below the gripper, so ...") gives one example: the features of that
object's VISIBLE OBJECTS box, GRIPPER POSITION's first point and the TCP's position
(`observation.state`) against the side the label names on each axis. A twin-spatial step's
phrase ("the red cube on the left") picks its box through the camera's affine fit from every
training step's point and TCP position (`image_axes`), which is stored with the head. The
boxes and the point are jittered by `--noise-px` (the layout heads write them to ~2 px). The
last `--val-episodes` of each directory are held out and scored; the head and its scores are
written into CKPT (`relation.safetensors`, config.json's "relation"), where the reasoner finds
them. Only the reasoning and state columns are read, so 600 episodes take seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from agent.reasoner import ecot
from agent.reasoner.models.relation import (SAID, RelationHead, features, fit_image_axes,
                                            pick_box, target_of)

from .data import episode_files


def _steps(paths):
    """(the trace's {tag: text}, the arm's state) of every recorded step in these files."""
    import pyarrow.parquet as pq
    for path in paths:
        t = pq.read_table(path, columns=["reasoning", "observation.state"]).to_pydict()
        for reasoning, state in zip(t["reasoning"], t["observation.state"]):
            yield dict(ecot.parse_trace(reasoning).steps), state


def image_axes(paths) -> np.ndarray | None:
    """The camera's affine fit (`fit_image_axes`) from every step's GRIPPER POSITION first
    point and TCP position."""
    grip, tcp = [], []
    for trace, state in _steps(paths):
        points = ecot.parse_gripper(trace.get(ecot.GRIPPER, ""))
        if points:
            grip.append(points[0])
            tcp.append(state[:3])
    return fit_image_axes(grip, tcp) if grip else None


def examples(paths, image_from_tcp=None) -> dict[str, np.ndarray]:
    """The relation examples of these episode files: arrays `box` [N, 4], `grip` [N, 2],
    `tcp` [N, 3], `carry` [N], `sides` [N, axes] (0: negative, 1: neither, 2: positive).
    With `image_from_tcp`, the twin-spatial steps' phrases pick their box too (`pick_box`)."""
    out: dict[str, list] = {k: [] for k in ("box", "grip", "tcp", "carry", "sides")}
    for trace, state in _steps(paths):
        said = SAID.match(trace.get(ecot.MOVE_REASONING, ""))
        target = target_of(trace.get(ecot.SUBTASK, ""))
        points = ecot.parse_gripper(trace.get(ecot.GRIPPER, ""))
        if not said or target is None or said.group(1) != target[0] or not points:
            continue
        box = pick_box(ecot.parse_boxes(trace.get(ecot.VISIBLE, "")), target[0], points[0],
                       image_from_tcp)
        if box is None:  # the target is out of view: the decoder's to write
            continue
        words = ecot.relation_words(said.group(2))
        out["box"].append(box)
        out["grip"].append(points[0])
        out["tcp"].append(state[:3])
        out["carry"].append(float(target[1]))
        out["sides"].append([1 if w is None else 2 if w == pair[1] else 0
                             for w, pair in zip(words, ecot.RELATION_PAIRS)])
    return {k: np.asarray(v, np.float32 if k != "sides" else np.int64) for k, v in out.items()}


def _concat(parts: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _features(ex: dict, rng=None, noise_px: float = 0.0) -> np.ndarray:
    box, grip = ex["box"], ex["grip"]
    if rng is not None and noise_px > 0:
        box = box + rng.normal(0, noise_px, box.shape).astype(np.float32)
        grip = grip + rng.normal(0, noise_px, grip.shape).astype(np.float32)
    return features(box, grip, ex["tcp"], ex["carry"])


def scores(head: RelationHead, ex: dict) -> dict:
    """Per axis: the share of examples whose side is the label's, and of those naming one."""
    import torch
    with torch.no_grad():
        pred = head(torch.as_tensor(_features(ex))).argmax(-1).numpy()
    y = ex["sides"]
    out = {}
    for a, axis in enumerate("xyz"[:len(ecot.RELATION_PAIRS)]):
        named = y[:, a] != 1
        out[axis] = {
            "accuracy": round(float((pred[:, a] == y[:, a]).mean()), 4),
            "accuracy_named": round(float((pred[named, a] == y[named, a]).mean()), 4)
            if named.any() else None}
    return out


def fit(train: dict, steps: int, batch: int, lr: float, noise_px: float, seed: int,
        progress: bool = True, image_from_tcp=None) -> RelationHead:
    import torch
    from tqdm import tqdm
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x0 = _features(train)
    head = RelationHead(x0.mean(0), x0.std(0) + 1e-6, image_from_tcp)
    opt = torch.optim.Adam(head.parameters(), lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr / 10)
    n = len(train["sides"])
    bar = tqdm(range(steps), desc="relation head", disable=not progress, file=sys.stderr,
               mininterval=1.0)
    for step in bar:
        idx = rng.integers(0, n, batch)
        part = {k: v[idx] for k, v in train.items()}
        logits = head(torch.as_tensor(_features(part, rng, noise_px)))
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, 3),
                                                 torch.as_tensor(part["sides"]).reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}", refresh=False)
    return head.eval()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="recorded directories, comma-separated")
    p.add_argument("--checkpoint", required=True,
                   help="the twin checkpoint (an export with layout heads) to write it into")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--noise-px", type=float, default=2.0,
                   help="Gaussian jitter (px) of the boxes and the gripper's point in training")
    p.add_argument("--val-episodes", type=int, default=4,
                   help="the last N episodes of each directory, held out and scored")
    p.add_argument("--test", default="",
                   help="recorded directories scored whole (held-out layouts), comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    ckpt = Path(args.checkpoint)
    try:
        meta = json.loads((ckpt / "config.json").read_text())
    except FileNotFoundError:
        print(f"error: --checkpoint {ckpt}: no config.json (a twin checkpoint directory)",
              file=sys.stderr)
        return 2
    if meta.get("heads") is None:
        print(f"error: --checkpoint {ckpt}: no layout heads (config.json \"heads\"); the relation "
              "head reads their boxes, so it needs them", file=sys.stderr)
        return 2
    if not meta.get("twin", {}).get("proprio_dims", 0):
        print(f"error: --checkpoint {ckpt}: its policy does not take the arm's state (trained "
              "without --proprio); the relation head reads the TCP's position, which the "
              "reasoner passes only to a policy that takes it", file=sys.stderr)
        return 2
    if not (args.steps >= 1 and args.batch_size >= 1 and args.noise_px >= 0
            and args.val_episodes >= 0):
        print("error: --steps and --batch-size are >= 1, --noise-px and --val-episodes >= 0",
              file=sys.stderr)
        return 2
    splits = []  # (training files, held-out files) per directory
    for d in (p.strip() for p in args.data.split(",") if p.strip()):
        files = episode_files(d)
        if len(files) <= args.val_episodes:
            print(f"error: --data {d}: {len(files)} episodes, not more than --val-episodes "
                  f"{args.val_episodes}", file=sys.stderr)
            return 2
        cut = len(files) - args.val_episodes
        splits.append((files[:cut], files[cut:]))
    axes = image_axes([f for fit_files, _ in splits for f in fit_files])
    train = _concat([examples(fit_files, axes) for fit_files, _ in splits])
    val_parts = [examples(held, axes) for _, held in splits if held]
    if not len(train["sides"]):
        print(f"error: --data {args.data}: no step relates its subtask's object to the gripper",
              file=sys.stderr)
        return 2
    head = fit(train, args.steps, args.batch_size, args.lr, args.noise_px, args.seed,
               not args.no_progress, axes)
    val = _concat(val_parts) if val_parts else None
    result = {"data": args.data, "examples": int(len(train["sides"])), "steps": args.steps,
              "noise_px": args.noise_px, "seed": args.seed,
              "val_examples": int(len(val["sides"])) if val is not None else 0,
              "val": scores(head, val) if val is not None and len(val["sides"]) else None}
    for d in (p.strip() for p in getattr(args, "test", "").split(",") if p.strip()):
        ex = examples(episode_files(d), axes)
        result.setdefault("test", {})[d] = {"examples": int(len(ex["sides"])),
                                            **(scores(head, ex) if len(ex["sides"]) else {})}
    head.save(ckpt, result)
    print(json.dumps(result, indent=2))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent.training.relation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
