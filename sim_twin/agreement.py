"""How far a policy's closed-loop moves agree with the expert's labels on the same states.

A rollout recorded with `twin record --policy` holds, per step, what ran (`action.executed`: the
policy's action, or the expert's where `--expert-prob` handed it the step) and the expert's label
for the state reached (`action`). Per translation axis: `same_way`, the share of the steps on
which the label moves more than `MIN_MOVE_M` that the executed move has the label's sign, and
`corr`, the correlation of the two; for the gripper, the share of steps on the label's side of
0.5. Each figure is given over all steps and over step windows (the first steps, from the ready
pose every demonstration starts in, against the later ones, where the policy's own states are).
The steps handed to the expert (the episode's `expert_steps` in meta/episodes.jsonl) are not
scored: its own action agrees with its label by construction.

Where the rollout keeps the policy's own trace (`policy.reasoning`, since session 17), the
report's `reasoning` part compares it with the label's trace on the policy's steps: the share
whose SUBTASK and whose MOVE are the label's, and per axis, of the steps whose label's MOVE
REASONING names the target's side from the gripper, the share where the policy's names the
same side (the free-running check's `side_acc`, on the closed loop's own states), and the share
where it names no side at all. The same shares are then split by whether the policy's own
numbers were right on the step (`grounded`: every labelled object listed under its name with
its box centre within `FOUND_PX` of the label's, and the gripper's first point within
`FOUND_PX` of the label's): a side wrong on grounded steps is the relation from the two points
to the word, one wrong on the others may be the boxes or the point it was read from.

`python -m sim_twin.agreement DIR [DIR ...] [--windows 0:10,10:30,30:]`"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from agent.training.metrics import FOUND_PX, MIN_MOVE_M, centre_px  # the offline check's bounds
AXES = ("x", "y", "z")
WINDOWS = ((0, 10), (10, 30), (30, None))


def agreement(executed: list[np.ndarray], labels: list[np.ndarray],
              expert_steps: list[list[int]] | None = None, windows=WINDOWS,
              min_move_m: float = MIN_MOVE_M) -> dict:
    """`executed`, `labels`: per rollout, (T, 7) arrays (dx, dy, dz in m, ..., gripper 0..1);
    `expert_steps`: per rollout, the step indices the expert acted on, left out (None: none).
    -> {"all": {...}, "steps a-b": {...}}, each {"x": {"same_way", "corr", "n"}, ..., "gripper":
    share, "steps": n (the policy's)}; a figure without steps to score is None."""
    if len(executed) != len(labels):
        raise ValueError(f"{len(executed)} executed sequences against {len(labels)} label ones")
    expert_steps = [[] for _ in executed] if expert_steps is None else expert_steps
    if len(expert_steps) != len(executed):
        raise ValueError(f"{len(expert_steps)} expert-step lists against {len(executed)} rollouts")
    policy = []
    for e, lab, ex in zip(executed, labels, expert_steps):
        if np.shape(e) != np.shape(lab) or np.ndim(e) != 2 or np.shape(e)[1] < 7:
            raise ValueError(f"executed {np.shape(e)} and labels {np.shape(lab)}: each rollout "
                             f"needs two (T, 7) arrays of the same length")
        mask = np.ones(len(e), bool)
        if len(ex) and not all(0 <= int(k) < len(e) for k in ex):
            raise ValueError(f"expert steps {min(ex)}..{max(ex)} outside a {len(e)}-step rollout")
        mask[np.asarray(ex, int)] = False
        policy.append(mask)
    out = {"all": _score(executed, labels, policy, 0, None, min_move_m)}
    for lo, hi in windows:
        out[f"steps {lo}-{'' if hi is None else hi - 1}"] = _score(executed, labels, policy, lo,
                                                                   hi, min_move_m)
    return out


def _score(executed, labels, policy, lo, hi, min_move_m) -> dict:
    e = [np.asarray(x, float)[lo:hi][m[lo:hi]] for x, m in zip(executed, policy)]
    lab = [np.asarray(x, float)[lo:hi][m[lo:hi]] for x, m in zip(labels, policy)]
    e, lab = (np.concatenate(v) if v else np.zeros((0, 7)) for v in (e, lab))
    res: dict = {"steps": int(len(e))}
    for k, axis in enumerate(AXES):
        moving = np.abs(lab[:, k]) > min_move_m
        same = np.sign(e[moving, k]) == np.sign(lab[moving, k])
        corr = None
        if len(e) > 2 and e[:, k].std() > 0 and lab[:, k].std() > 0:
            corr = round(float(np.corrcoef(e[:, k], lab[:, k])[0, 1]), 3)
        res[axis] = {"same_way": round(float(same.mean()), 3) if moving.any() else None,
                     "corr": corr, "n": int(moving.sum())}
    res["gripper"] = (round(float(np.mean((e[:, 6] > 0.5) == (lab[:, 6] > 0.5))), 3)
                      if len(e) else None)
    return res


def load_rollouts(root: str | Path) -> tuple[list[np.ndarray], list[np.ndarray], list[list[int]]]:
    """Every episode's (action.executed, action, expert_steps) of a recorded dataset (a
    recording from before `expert_steps` was written: none)."""
    from .dataset import episode_paths, load_episode_meta, read_table
    executed, labels = [], []
    for path in episode_paths(root):
        t = read_table(path, ["action.executed", "action"])
        executed.append(np.asarray(t["action.executed"], float))
        labels.append(np.asarray(t["action"], float))
    if not executed:
        raise ValueError(f"{root}: no recorded episodes (data/chunk-*/episode_*.parquet)")
    return executed, labels, [m.get("expert_steps", []) for m in load_episode_meta(root)]


def reasoning_agreement(own: list[list[str]], labels: list[list[str]]) -> dict:
    """`own`, `labels`: per rollout, the policy's trace text per step ("" where it wrote none)
    and the label's. -> {"steps": n, "subtask": share, "move": share, "side": {"x": share, ...},
    "side_none": {"x": share, ...}, "grounded": {"steps": n, "side": ..., "side_none": ...},
    "ungrounded": {the same}} over the steps with a trace of the policy's; `side_none`: of the
    steps whose label names a side, the share where the policy's names none; `grounded`: the
    steps whose own boxes and gripper point were right (`grounded()`). A share without steps
    to score is None."""
    from agent.reasoner import ecot
    if len(own) != len(labels):
        raise ValueError(f"{len(own)} policy trace sequences against {len(labels)} label ones")
    subtask, move = [], []
    # per part: the steps scored, and per axis the (said, meant) sides where the label names one
    parts = {part: [0, {axis: [] for axis in AXES}] for part in ("all", "grounded", "ungrounded")}
    for i, (mine_ep, truth_ep) in enumerate(zip(own, labels)):
        if len(mine_ep) != len(truth_ep):
            raise ValueError(f"rollout {i}: {len(mine_ep)} policy traces for {len(truth_ep)} steps")
        for text, label in zip(mine_ep, truth_ep):
            if not text:
                continue
            mine, truth = ecot.parse_trace(text), ecot.parse_trace(label)
            subtask.append(mine.get(ecot.SUBTASK).strip() == truth.get(ecot.SUBTASK).strip())
            move.append(mine.get(ecot.MOVE).strip() == truth.get(ecot.MOVE).strip())
            said = ecot.relation_words(mine.get(ecot.MOVE_REASONING))
            meant = ecot.relation_words(truth.get(ecot.MOVE_REASONING))
            for part in ("all", "grounded" if grounded(mine, truth) else "ungrounded"):
                parts[part][0] += 1
                for axis, a, b in zip(AXES, said, meant):
                    if b is not None:
                        parts[part][1][axis].append((a, b))
    share = lambda v: round(float(np.mean(v)), 3) if v else None

    def scored(part: str) -> dict:
        steps, named = parts[part]
        return {"steps": steps,
                "side": {axis: share([a == b for a, b in v]) for axis, v in named.items()},
                "side_none": {axis: share([a is None for a, _ in v]) for axis, v in named.items()}}
    every = scored("all")
    return {"steps": len(subtask), "subtask": share(subtask), "move": share(move),
            "side": every["side"], "side_none": every["side_none"],
            "grounded": scored("grounded"), "ungrounded": scored("ungrounded")}


def grounded(mine, truth, px: float = FOUND_PX) -> bool:
    """Whether a policy's trace (`ecot.Trace`) has the numbers its MOVE REASONING is read from
    right: every object the label's VISIBLE OBJECTS lists has a box of that name in the
    policy's whose centre is within `px` of it, and the policy's first GRIPPER POSITION point
    is within `px` of the label's (the label listing no objects or no point: not grounded)."""
    from agent.reasoner import ecot
    theirs = ecot.parse_boxes(truth.get(ecot.VISIBLE))
    ours = ecot.parse_boxes(mine.get(ecot.VISIBLE))
    if not theirs or not all(any(n == name and centre_px(b, box) <= px for n, b in ours)
                             for name, box in theirs):
        return False
    a, b = ecot.parse_gripper(mine.get(ecot.GRIPPER)), ecot.parse_gripper(truth.get(ecot.GRIPPER))
    return bool(a and b) and float(np.hypot(a[0][0] - b[0][0], a[0][1] - b[0][1])) <= px


def load_traces(root: str | Path) -> tuple[list[list[str]], list[list[str]]] | None:
    """Every episode's (policy.reasoning, reasoning) texts; None for a recording without the
    policy's traces (made before they were kept)."""
    from .dataset import POLICY_REASONING_KEY, episode_paths, read_table
    import pyarrow.parquet as pq
    paths = episode_paths(root)
    if not paths or POLICY_REASONING_KEY not in pq.read_schema(paths[0]).names:
        return None
    own, labels = [], []
    for path in paths:
        t = read_table(path, [POLICY_REASONING_KEY, "reasoning"])
        own.append(t[POLICY_REASONING_KEY])
        labels.append(t["reasoning"])
    return own, labels


def parse_windows(spec: str) -> tuple[tuple[int, int | None], ...]:
    """'0:10,30:' -> ((0, 10), (30, None)); ValueError names the bad part."""
    out = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        lo, sep, hi = part.partition(":")
        try:
            if not sep:
                raise ValueError
            w = (int(lo or 0), int(hi) if hi else None)
        except ValueError:
            raise ValueError(f"--windows: {part!r} is not a step range like 0:10 or 30:") from None
        if w[1] is not None and w[1] <= w[0]:
            raise ValueError(f"--windows: {part!r} is empty (its end is not after its start)")
        out.append(w)
    return tuple(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_twin.agreement",
                                description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+", help="datasets recorded with twin record --policy")
    p.add_argument("--windows", default=",".join(f"{lo}:{'' if hi is None else hi}"
                                                  for lo, hi in WINDOWS))
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        windows = parse_windows(args.windows)
        report = {}
        for d in args.dirs:
            report[d] = agreement(*load_rollouts(d), windows=windows)
            traces = load_traces(d)
            if traces is not None:
                report[d]["reasoning"] = reasoning_agreement(*traces)
    except ValueError as e:
        p.error(str(e))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
