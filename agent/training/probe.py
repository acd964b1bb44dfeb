"""Where the image tokens say they are: a linear probe of each token's place on the image grid.

For the vision tower's output and for the decoder's input (the projector's output, plus the grid
embedding of a checkpoint with `image_pos`), a ridge regression from one token's features to its
row and column is fitted on the tokens of half the frames and scored on the other half, as the
mean absolute error in grid cells. Guessing the middle scores `chance_cells` (12/7 = 1.71 on a
7 x 7 grid). Under the decoder's rotary positions an attended token's value carries no place, so
what the decoder can know of where a patch is, is what this probe reads from its input.

`python -m agent.training.probe --checkpoint DIR --data DIR [--episodes 0:8] [--frames 64]`"""

from __future__ import annotations

import argparse
import json

import numpy as np

RIDGE = 1e-3  # times the features' mean variance: enough to keep the fit well posed


def grid_probe(model, pixel_values, ridge: float = RIDGE) -> dict:
    """{"tower": {"row_cells", "col_cells"}, "decoder_input": {...}, "chance_cells", "frames"}
    for `pixel_values` [N, 3, 224, 224] (N >= 2; fitted on the first half, scored on the rest)."""
    import torch
    n = int(pixel_values.shape[0])
    if n < 2:
        raise ValueError(f"the grid probe needs at least 2 frames (fit on half, score on the "
                         f"rest), got {n}")
    with torch.no_grad():
        tower = model.vision(pixel_values)
        dec = model.project(tower)
    tokens = tower.shape[1]
    side = int(round(tokens ** 0.5))
    place = np.array([(k // side, k % side) for k in range(tokens)], float)
    half = n // 2
    out = {}
    for name, feats in (("tower", tower), ("decoder_input", dec)):
        x = feats.float().numpy()
        fit, test = _ridge_fit(x[:half], place, ridge), x[half:]
        err = np.abs(_ridge_apply(fit, test) - place[None]).mean(axis=(0, 1))
        out[name] = {"row_cells": round(float(err[0]), 3), "col_cells": round(float(err[1]), 3)}
    out["chance_cells"] = round(float(np.abs(place[:, 1] - place[:, 1].mean()).mean()), 3)
    out["frames"] = n
    return out


def _ridge_fit(x: np.ndarray, place: np.ndarray, ridge: float):
    """x [F, T, D] features of F frames' T tokens; place [T, 2] -> (mean, weights, bias)."""
    flat = x.reshape(-1, x.shape[-1]).astype(np.float64)
    y = np.tile(place, (x.shape[0], 1))
    mean = flat.mean(0)
    c = flat - mean
    gram = c.T @ c
    lam = ridge * np.trace(gram) / gram.shape[0]
    w = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), c.T @ (y - y.mean(0)))
    return mean, w, y.mean(0)


def _ridge_apply(fit, x: np.ndarray) -> np.ndarray:
    mean, w, bias = fit
    return (x.astype(np.float64) - mean) @ w + bias


def probe_checkpoint(ckpt_dir: str, data_dir: str, indices: list[int], frames: int = 64) -> dict:
    """The grid probe of a checkpoint on `frames` evenly spaced recorded steps of `indices`."""
    import torch
    from agent.reasoner.models.twin import TwinPolicy, preprocess
    from . import data as D
    model = TwinPolicy.load(ckpt_dir).eval()
    episodes, _ = D.load_steps(data_dir, indices=indices)
    steps = [s for ep in episodes for s in ep]
    if not steps:
        raise ValueError(f"{data_dir}: no recorded steps in episodes {indices}")
    pick = np.linspace(0, len(steps) - 1, min(frames, len(steps))).astype(int)
    # Interleaved, so both halves span the episodes.
    pick = np.concatenate([pick[0::2], pick[1::2]])
    pix = torch.cat([preprocess(D.decode_image(steps[i].image_jpeg).copy()) for i in pick])
    return {"checkpoint": ckpt_dir, **grid_probe(model, pix)}


def main(argv=None) -> int:
    from .metrics import episode_indices
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", default="0:8",
                   help="a python slice of episode indices (0:8) or a comma list (288,310,340)")
    p.add_argument("--frames", type=int, default=64)
    args = p.parse_args(argv)
    try:
        idx = episode_indices(args.data, args.episodes)
        print(json.dumps(probe_checkpoint(args.checkpoint, args.data, idx, args.frames)))
    except ValueError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
