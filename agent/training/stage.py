"""Fits a checkpoint's stage head (agent/reasoner/models/stage.py) on recorded labels.

    python -m agent.training.stage --data DIR[,DIR2...] --checkpoint CKPT [--steps 3000]

Every recorded step whose PLAN is a twin plan and whose SUBTASK is one of its steps gives one
example: the features of each stage's object and place boxes (VISIBLE OBJECTS), GRIPPER
POSITION's first point and the arm's state (`observation.state`: TCP x, y, z and the hand's
opening) against the (stage, step) slot of SUBTASK in the plan. As for the relation head
(agent/training/relation.py), a twin-spatial phrase picks its box through the camera's fit,
the boxes and the point are jittered by `--noise-px` (and each object and place left unseen
with probability `--drop`, as the layout heads miss some), the last `--val-episodes` of each
directory are held out and scored, and the head and its scores are written into CKPT
(`stage.safetensors`, config.json's "stage"), where the reasoner finds them.
"""

from __future__ import annotations

import argparse
import sys
from functools import partial

import numpy as np

from agent.reasoner import ecot
from agent.reasoner.models.stage import StageHead, StageInput, features, slot_mask, stage_input
from agent.reasoner.plan import MAX_STEPS, flat_index, locate, parse_plan
from agent.reasoner.proprio import OBSERVATION_STATE_DIMS

from .head_fit import add_fit_arguments, fit_main, recorded_steps, run_fit, train_head


def examples(paths, image_from_tcp=None, reader=None) -> dict[str, np.ndarray]:
    """The stage examples of these episode files: `StageInput`'s arrays [N, ...] and `slot`
    [N] (stage * MAX_STEPS + step)."""
    rows: list[StageInput] = []
    slots: list[int] = []
    for trace, state in recorded_steps(paths, reader):
        stages = parse_plan(trace.get(ecot.PLAN, ""))
        points = ecot.parse_gripper(trace.get(ecot.GRIPPER, ""))
        index = flat_index(stages, trace.get(ecot.SUBTASK, "")) if stages else None
        if index is None or not points:
            continue
        x = stage_input(stages, ecot.parse_boxes(trace.get(ecot.VISIBLE, "")), points[0],
                        [state[d] for d in OBSERVATION_STATE_DIMS], image_from_tcp)
        if x is None:
            continue
        s, k = locate(stages, index)
        rows.append(x)
        slots.append(s * MAX_STEPS + k)
    empty = stage_input((), (), (0, 0), (0.0,) * 4)  # each field's shape and type, for none
    out = {f: np.stack([getattr(r, f) for r in rows]) if rows else
           np.zeros((0, *getattr(empty, f).shape), getattr(empty, f).dtype)
           for f in StageInput.__dataclass_fields__}
    out["slot"] = np.asarray(slots, np.int64)
    return out


def _input(ex: dict) -> StageInput:
    return StageInput(*(ex[f] for f in StageInput.__dataclass_fields__))


def _logits(head: StageHead, x: StageInput):
    import torch
    mask = torch.as_tensor(slot_mask(x.exists, x.goal).reshape(len(x.exists), -1))
    return head(torch.as_tensor(features(x)), mask)


def scores(head: StageHead, ex: dict) -> dict:
    """The share of examples whose slot is the label's, in all and per labelled step of a
    stage (`step_k`: its accuracy and count), and the share whose stage is the label's."""
    import torch
    with torch.no_grad():
        pred = _logits(head, _input(ex)).argmax(-1).numpy()
    y = ex["slot"]
    out = {"accuracy": round(float((pred == y).mean()), 4),
           "stage_accuracy": round(float((pred // MAX_STEPS == y // MAX_STEPS).mean()), 4)}
    for k in range(MAX_STEPS):
        at = y % MAX_STEPS == k
        if at.any():
            out[f"step_{k}"] = {"accuracy": round(float((pred[at] == y[at]).mean()), 4),
                                "n": int(at.sum())}
    return out


def fit(train: dict, steps: int, batch: int, lr: float, noise_px: float, seed: int,
        progress: bool = True, image_from_tcp=None, drop: float = 0.0) -> StageHead:
    import torch
    x0 = features(_input(train))
    head = StageHead(x0.mean(0), x0.std(0) + 1e-6, image_from_tcp)

    def batch_loss(idx, rng):
        part = _input(train).take(idx)
        part = part.jittered(rng, noise_px) if noise_px > 0 else part
        logits = _logits(head, part.dropped(rng, drop) if drop > 0 else part)
        return torch.nn.functional.cross_entropy(logits, torch.as_tensor(train["slot"][idx]))

    return train_head(head, len(train["slot"]), batch_loss, steps, batch, lr, seed, progress,
                      "stage head")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fit_arguments(p)
    p.add_argument("--drop", type=float, default=0.1,
                   help="in training, the probability that each object and place is left unseen "
                        "(its box zeroed), as the layout heads miss some on new layouts")


def run(args) -> int:
    drop = getattr(args, "drop", 0.1)
    if not 0 <= drop < 1:
        print(f"error: --drop {drop}: a probability in [0, 1)", file=sys.stderr)
        return 2
    return run_fit(args, "stage head", examples, "slot", partial(fit, drop=drop), scores,
                   "no step's SUBTASK is a step of a twin PLAN", {"drop": drop})


def main(argv=None) -> int:
    return fit_main("python -m agent.training.stage", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
