"""What the small heads fitted on recorded labels share (the relation head, agent/training/
relation.py; the stage head, agent/training/stage.py): the recorded steps' traces and arm
states, the camera's fit, the checks on the checkpoint they go into, the held-out split and the
training loop."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from agent.reasoner import ecot
from agent.reasoner.models.relation import fit_image_axes

from .data import episode_files


def recorded_steps(paths, reader=None):
    """(the trace's {tag: text}, the arm's state) of every recorded step in these files. With
    `reader` (heads_read.HeadsReader: `--boxes heads`) the trace's VISIBLE OBJECTS and GRIPPER
    POSITION are the layout heads' reading of the step's frame, the rest the label's."""
    import pyarrow.parquet as pq
    from .heads_read import with_layout
    for path in paths:
        t = pq.read_table(path, columns=["reasoning", "observation.state"]).to_pydict()
        layouts = reader.of_file(path) if reader is not None else None
        for i, (reasoning, state) in enumerate(zip(t["reasoning"], t["observation.state"])):
            trace = dict(ecot.parse_trace(reasoning).steps)
            yield (trace if layouts is None else with_layout(trace, layouts[i])), state


def image_axes(paths) -> np.ndarray | None:
    """The camera's affine fit (`fit_image_axes`) from every step's GRIPPER POSITION first
    point and TCP position."""
    grip, tcp = [], []
    for trace, state in recorded_steps(paths):
        points = ecot.parse_gripper(trace.get(ecot.GRIPPER, ""))
        if points:
            grip.append(points[0])
            tcp.append(state[:3])
    return fit_image_axes(grip, tcp) if grip else None


def checkpoint_error(ckpt: Path, head: str) -> str | None:
    """Why `head` cannot go into the twin checkpoint `ckpt` (it reads the layout heads' boxes
    and the arm's state), or None where it can."""
    try:
        meta = json.loads((ckpt / "config.json").read_text())
    except FileNotFoundError:
        return f"--checkpoint {ckpt}: no config.json (a twin checkpoint directory)"
    if meta.get("heads") is None:
        return (f"--checkpoint {ckpt}: no layout heads (config.json \"heads\"); the {head} reads "
                "their boxes, so it needs them")
    if not meta.get("twin", {}).get("proprio_dims", 0):
        return (f"--checkpoint {ckpt}: its policy does not take the arm's state (trained without "
                f"--proprio); the {head} reads it, and the reasoner passes it only to a policy "
                "that takes it")
    return None


def split_episodes(data: str, val_episodes: int) -> list[tuple[list, list]] | str:
    """(training files, held-out files: the last `val_episodes`) per comma-separated recorded
    directory, or the error naming the directory with too few episodes."""
    splits = []
    for d in (p.strip() for p in data.split(",") if p.strip()):
        files = episode_files(d)
        if len(files) <= val_episodes:
            return (f"--data {d}: {len(files)} episodes, not more than --val-episodes "
                    f"{val_episodes}")
        cut = len(files) - val_episodes
        splits.append((files[:cut], files[cut:]))
    return splits


def concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def train_head(head, n: int, batch_loss, steps: int, batch: int, lr: float, seed: int,
               progress: bool, desc: str):
    """Adam with a cosine schedule on `batch_loss(indices, rng) -> loss` over `n` examples."""
    import torch
    from tqdm import tqdm
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(head.parameters(), lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr / 10)
    bar = tqdm(range(steps), desc=desc, disable=not progress, file=sys.stderr, mininterval=1.0)
    for step in bar:
        loss = batch_loss(rng.integers(0, n, batch), rng)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}", refresh=False)
    return head.eval()


def add_fit_arguments(p, steps: int = 3000, lr: float = 3e-3) -> None:
    """The options every head fit takes."""
    p.add_argument("--data", required=True, help="recorded directories, comma-separated")
    p.add_argument("--checkpoint", required=True,
                   help="the twin checkpoint (an export with layout heads) to write it into")
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--noise-px", type=float, default=2.0,
                   help="Gaussian jitter (px) of the boxes and the gripper's point in training")
    p.add_argument("--val-episodes", type=int, default=4,
                   help="the last N episodes of each directory, held out and scored")
    p.add_argument("--test", default="",
                   help="recorded directories scored whole (held-out layouts), comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--boxes", choices=("labels", "heads"), default="labels",
                   help="the boxes and gripper point the head is fitted and scored on: the "
                        "labels' (jittered by --noise-px), or the checkpoint's layout heads' "
                        "reading of each frame, as deployed (agent/training/heads_read.py)")
    p.add_argument("--heads-cache", default=None,
                   help="with --boxes heads: where the frames' readings are cached (default: "
                        "the agent's cache dir, heads-read/)")
    p.add_argument("--no-progress", action="store_true")


def fit_arguments_error(args) -> str | None:
    if not (args.steps >= 1 and args.batch_size >= 1 and args.noise_px >= 0
            and args.val_episodes >= 0):
        return "--steps and --batch-size are >= 1, --noise-px and --val-episodes >= 0"
    return None


def run_fit(args, name: str, examples, count_key: str, fit, scores, none_error: str,
            extra: dict | None = None) -> int:
    """A head fit's command: checks, the examples of the training and held-out episodes
    (`examples(files, image_from_tcp, reader) -> dict of arrays`, `count_key` one of them;
    `reader`: the layout heads' reading with `--boxes heads`, else None), `fit(train,
    steps, batch, lr, noise_px, seed, progress, image_from_tcp) -> head`, its `scores(head,
    examples)` on the held-out and the `--test` episodes, written with the head into the
    checkpoint and printed as JSON (with `extra`, the fit's own settings)."""
    ckpt = Path(args.checkpoint)
    error = checkpoint_error(ckpt, name) or fit_arguments_error(args)
    splits = split_episodes(args.data, args.val_episodes) if error is None else error
    if isinstance(splits, str):
        print(f"error: {splits}", file=sys.stderr)
        return 2
    axes = image_axes([f for fit_files, _ in splits for f in fit_files])  # the labels' camera
    boxes, reader = getattr(args, "boxes", "labels"), None
    if boxes == "heads":
        from .heads_read import HeadsReader
        reader = HeadsReader(ckpt, args.heads_cache, progress=not args.no_progress)
    train = concat([examples(fit_files, axes, reader) for fit_files, _ in splits])
    val_parts = [examples(held, axes, reader) for _, held in splits if held]
    if not len(train[count_key]):
        print(f"error: --data {args.data}: {none_error}", file=sys.stderr)
        return 2
    head = fit(train, args.steps, args.batch_size, args.lr, args.noise_px, args.seed,
               not args.no_progress, axes)
    val = concat(val_parts) if val_parts else None
    result = {"data": args.data, "examples": int(len(train[count_key])), "steps": args.steps,
              "noise_px": args.noise_px, "seed": args.seed,
              "boxes": boxes, **(extra or {}),
              "val_examples": int(len(val[count_key])) if val is not None else 0,
              "val": scores(head, val) if val is not None and len(val[count_key]) else None}
    for d in (p.strip() for p in getattr(args, "test", "").split(",") if p.strip()):
        ex = examples(episode_files(d), axes, reader)
        result.setdefault("test", {})[d] = {"examples": int(len(ex[count_key])),
                                            **(scores(head, ex) if len(ex[count_key]) else {})}
    head.save(ckpt, result)
    print(json.dumps(result, indent=2))
    return 0


def fit_main(prog: str, doc: str, add_arguments, run, argv=None) -> int:
    """A head fit's `main`: its options (`add_arguments`) parsed and `run`."""
    p = argparse.ArgumentParser(prog=prog, description=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))
