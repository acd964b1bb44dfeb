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

import numpy as np

from agent.reasoner import ecot
from agent.reasoner.models.relation import SAID, RelationHead, features, pick_box, target_of

from .head_fit import add_fit_arguments, fit_main, recorded_steps, run_fit, train_head


def examples(paths, image_from_tcp=None, reader=None) -> dict[str, np.ndarray]:
    """The relation examples of these episode files: arrays `box` [N, 4], `grip` [N, 2],
    `tcp` [N, 3], `carry` [N], `sides` [N, axes] (0: negative, 1: neither, 2: positive).
    With `image_from_tcp`, the twin-spatial steps' phrases pick their box too (`pick_box`)."""
    out: dict[str, list] = {k: [] for k in ("box", "grip", "tcp", "carry", "sides")}
    for trace, state in recorded_steps(paths, reader):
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
    x0 = _features(train)
    head = RelationHead(x0.mean(0), x0.std(0) + 1e-6, image_from_tcp)

    def batch_loss(idx, rng):
        part = {k: v[idx] for k, v in train.items()}
        logits = head(torch.as_tensor(_features(part, rng, noise_px)))
        return torch.nn.functional.cross_entropy(logits.reshape(-1, 3),
                                                 torch.as_tensor(part["sides"]).reshape(-1))

    return train_head(head, len(train["sides"]), batch_loss, steps, batch, lr, seed, progress,
                      "relation head")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fit_arguments(p)


def run(args) -> int:
    return run_fit(args, "relation head", examples, "sides", fit, scores,
                   "no step relates its subtask's object to the gripper")


def main(argv=None) -> int:
    return fit_main("python -m agent.training.relation", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
