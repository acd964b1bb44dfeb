"""Action error of a checkpoint on recorded steps, two ways.

Teacher-forced (default): the 7 action ids read off the logits (argmax over the action bins, the
ground-truth trace in the context), decoded and compared with the label.
Free-running (`--free`): the model writes its own trace greedily, as in closed loop, then its
action; this is the figure that predicts closed-loop behaviour (a wrong "the cube is held" in the
model's own trace takes its action with it). It also scores the trace: the subtask against the
demonstration's, the mean pixel error of the VISIBLE OBJECTS boxes, and the share of small and
large objects the model places (a box of the right name within FOUND_PX).

`python -m agent.training.metrics --checkpoint DIR --data DIR [--episodes -8:] [--free]`"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np

SMALL_BOX_PX = 20  # in the labels' 256 px frame: the cubes are 9-12 px, the bowl and plate 25-30
FOUND_PX = 6.0     # about 2 cm on the table
MIN_MOVE_M = 0.005  # a label moves along an axis: same_way here, sim_twin.agreement's too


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
    enc, acts = checkpoint_encoder(tok, ckpt_dir), ActionTokenizer(len(tok))
    stats = load_stats(f"{ckpt_dir}/dataset_statistics.json")
    episodes, _ = D.load_steps(data_dir, indices=indices)
    steps = [s for ep in episodes for s in ep]
    rng = np.random.default_rng(0)
    steps = [steps[i] for i in sorted(rng.choice(len(steps), min(max_steps, len(steps)), replace=False))]
    pred, true = [], []
    with torch.no_grad():
        for i in range(0, len(steps), batch_size):
            chunk = steps[i:i + batch_size]
            batch = D.collate(enc, [(s, None) for s in chunk], proprio_dims=_proprio_dims(model))
            logits = model(batch["input_ids"], batch["pixel_values"], batch["attention_mask"],
                           proprio=batch.get("proprio")).logits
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


def free_running_error(ckpt_dir: str, data_dir: str, indices: list[int], max_steps: int = 48,
                       max_new_tokens: int = 400, force_upto: str | None = None,
                       first_steps: int = 0, flip_sides: bool = False,
                       flip_full: bool = False, heads: bool = False,
                       relation: bool = False, stage: bool = False) -> dict:
    """{"abs_m", "gripper_acc", "subtask_acc", "box_px", "small_found", "large_found",
    "same_way", "side_acc", "no_action", "n"}: greedy generation of the whole trace and action on
    `max_steps` evenly spaced recorded steps. `small_found` / `large_found`: the share of the
    demonstration's objects (boxes under / from `SMALL_BOX_PX` wide: the cubes, the bar, the
    can against the bowl and the plate) for which the model lists one of that name whose centre
    is within `FOUND_PX` of it (box_px only scores lists whose names all match). `same_way`:
    per axis, the share of the labels' moves the action follows (`same_way()`). `side_acc`: per
    axis, of the steps whose MOVE REASONING names the target's side from the gripper
    (`ecot.relation_words`), the share where the model's names the same side. `force_upto`
    (a tag) teacher-forces the demonstration's trace up to and including that tag's text and
    lets the model write the rest: which reasoning step the action's error comes from.
    `first_steps` > 0 scores only each episode's first that many steps (then `max_steps` of
    those): the ready pose's neighbourhood, where a closed loop's first moves are decided.
    `flip_sides` scores only the steps whose trace `data.flip_side` flips, each against its
    flipped trace (the target's box mirrored about the gripper's column, the sideways word
    swapped); with `force_upto` past the boxes and the point, side_acc's y is then the share
    whose side word follows the numbers written rather than the image (the action is the
    image's and is not meaningful against the flipped trace's side). With `force_upto` the
    boxes alone, the model writes the gripper's points itself: whether the side follows the
    mirrored box rather than a path it draws from the image. `flip_full`: the traces
    are `flip_side(..., full=True)`'s, the gripper's next points mirrored too (what
    `--side-flip-full` trains on); same_way still scores against the recorded action.
    `heads`: the checkpoint's layout heads write VISIBLE OBJECTS and GRIPPER POSITION's first
    point, as the reasoner does with them (agent/reasoner/models/heads.py): the model writes
    up to the VISIBLE OBJECTS tag, the heads' boxes follow (and the gripper's opening where
    GRIPPER POSITION comes next), then the model writes the rest; the box figures then score
    the heads. `relation` (with `heads`): the checkpoint's relation head opens MOVE REASONING
    with the side of the SUBTASK's object, as the reasoner does with it
    (agent/reasoner/models/relation.py): the model writes up to the MOVE REASONING tag, the
    opening follows, the model writes the rest. `stage` (with `heads`): the checkpoint's stage
    head writes SUBTASK REASONING and SUBTASK (agent/reasoner/models/stage.py): the model writes
    up to the SUBTASK REASONING tag, the head's two steps follow; SUBTASK's figure then scores
    the head."""
    import torch
    from transformers import PreTrainedTokenizerFast
    from agent.reasoner import ecot
    from agent.reasoner.actions import ActionTokenizer, load_stats
    from agent.reasoner.models.twin import TwinPolicy, preprocess
    from . import data as D
    from agent.reasoner.models.relation import RelationHead, relation_opening
    from agent.reasoner.models.stage import StageHead, stage_steps
    from agent.reasoner.proprio import OBSERVATION_STATE_DIMS
    layout_heads = checkpoint_heads(ckpt_dir) if heads else None
    relation_head = fitted_head(RelationHead, ckpt_dir, heads) if relation else None
    stage_head = fitted_head(StageHead, ckpt_dir, heads) if stage else None
    if heads and (force_upto or flip_sides):
        raise ValueError("heads: the heads write the boxes; it does not take force_upto or "
                         "flip_sides")
    if flip_full and not flip_sides:
        raise ValueError("flip_full: the full flips are a kind of flip_sides; set both")
    if first_steps < 0:
        raise ValueError(f"first_steps: {first_steps} < 0 (0 scores every step)")
    model = TwinPolicy.load(ckpt_dir).eval()
    tok = PreTrainedTokenizerFast.from_pretrained(ckpt_dir)
    acts, stats = ActionTokenizer(len(tok)), load_stats(f"{ckpt_dir}/dataset_statistics.json")
    action_id = tok.convert_tokens_to_ids(ecot.ACTION)
    enc = checkpoint_encoder(tok, ckpt_dir)
    if force_upto is not None and force_upto not in ecot.TAGS[:-1]:
        raise ValueError(f"force_upto: {force_upto!r} is not a reasoning tag; "
                         f"one of {', '.join(ecot.TAGS[:-1])}")
    if flip_sides and (force_upto is None or
                       enc.order.index(force_upto) < enc.order.index(ecot.VISIBLE)):
        raise ValueError("flip_sides: the flipped box must be given; force the trace up to "
                         "'VISIBLE OBJECTS:' (the model writes the gripper's points) or a tag "
                         "after it and the gripper's point (e.g. 'SUBTASK:' in the "
                         "gripper-first order)")
    episodes, _ = D.load_steps(data_dir, indices=indices)
    steps = [s for ep in episodes for s in (ep[:first_steps] if first_steps else ep)]
    if flip_sides:
        steps = [replace(s, reasoning=f) for s in steps
                 if (f := D.flip_side(s.reasoning, flip_full))]
        if not steps:
            raise ValueError(f"flip_sides: no step of {data_dir} {indices} flips cleanly")
    steps = [steps[i] for i in np.linspace(0, len(steps) - 1, min(max_steps, len(steps))).astype(int)]
    err, grip, subtask, box, missing = [], [], [], [], 0
    moves: list[tuple[np.ndarray, np.ndarray]] = []  # (predicted, labelled) translation, m
    found: dict[str, list[bool]] = {"small": [], "large": []}
    sides: dict[str, list[bool]] = {axis: [] for axis in "xyz"}
    with torch.no_grad():
        for s in steps:
            prompt = [tok.bos_token_id] + tok.encode(ecot.prompt_text(s.instruction),
                                                     add_special_tokens=False)
            # The first tag is given, as the reasoner gives it (the model learnt each step's
            # end tag, never the first): before session 24 the check left it out, and the
            # model, off its training sequences, wrote a wrong TASK and PLAN.
            forced: list[int] = [] if force_upto else [enc.tag_id[enc.order[0]]]
            for tag, content in (enc.trace_ids(s.reasoning) if force_upto else []):
                forced += [enc.tag_id[tag]] + content
                if tag == force_upto:
                    break
            prompt += forced
            dims = _proprio_dims(model)
            proprio = torch.from_numpy(s.state[list(dims)][None].astype(np.float32)) \
                if dims else None
            pixels = preprocess(D.decode_image(s.image_jpeg).copy())
            generate = lambda ids, eos: model.llm.generate(  # noqa: E731
                inputs_embeds=model.inputs_embeds(torch.tensor([ids]), pixels, proprio),
                max_new_tokens=max_new_tokens, do_sample=False, eos_token_id=eos,
                attention_mask=torch.ones((1, len(ids) + model.cfg.num_image_tokens),
                                          dtype=torch.long),
                pad_token_id=tok.pad_token_id)[0].tolist()
            if layout_heads is not None:  # the model up to VISIBLE OBJECTS, then the heads'
                forced = generate(prompt, [enc.tag_id[ecot.VISIBLE], tok.eos_token_id])
                lay = layout_heads.read(model.vision(pixels)[0])
                if forced[-1:] == [enc.tag_id[ecot.VISIBLE]]:
                    forced += heads_ids(lay, enc)
                prompt += forced
                ids = lambda text: tok.encode(" " + text, add_special_tokens=False)  # noqa: E731
                if stage_head is not None:  # up to SUBTASK REASONING, then the head's two steps
                    more = generate(prompt, [enc.tag_id[ecot.SUBTASK_REASONING], tok.eos_token_id])
                    if more[-1:] == [enc.tag_id[ecot.SUBTASK_REASONING]]:
                        plan = ecot.parse_trace(tok.decode(forced + more)).get(ecot.PLAN)
                        written = stage_steps(stage_head, lay, plan or "",
                                              s.state[list(OBSERVATION_STATE_DIMS)])
                        if written:
                            after = enc.order[enc.order.index(ecot.SUBTASK) + 1]
                            more += ids(written[ecot.SUBTASK_REASONING]) + [
                                enc.tag_id[ecot.SUBTASK]] + ids(written[ecot.SUBTASK]) + [
                                enc.tag_id[after]]
                    forced += more
                    prompt += more
                if relation_head is not None:  # up to MOVE REASONING, then the head's opening
                    at = prompt[-1:] == [enc.tag_id[ecot.MOVE_REASONING]]  # the stage head's end
                    more = [] if at else generate(
                        prompt, [enc.tag_id[ecot.MOVE_REASONING], tok.eos_token_id])
                    if (prompt + more)[-1:] == [enc.tag_id[ecot.MOVE_REASONING]]:
                        sub = ecot.parse_trace(tok.decode(forced + more)).get(ecot.SUBTASK)
                        text = relation_opening(relation_head, lay, sub or "", s.state[:3])
                        more += ids(text) if text else []
                    forced += more
                    prompt += more
            out = generate(prompt, tok.eos_token_id)
            out = forced + out
            k = out.index(action_id) if action_id in out else len(out)
            mine, truth = ecot.parse_trace(tok.decode(out[:k])), ecot.parse_trace(s.reasoning)
            subtask.append(mine.get(ecot.SUBTASK).strip() == truth.get(ecot.SUBTASK).strip())
            same = ecot.same_sides(mine.get(ecot.MOVE_REASONING), truth.get(ecot.MOVE_REASONING))
            for axis, right in zip("xyz", same):
                if right is not None:
                    sides[axis].append(right)
            a, b = (sorted(ecot.parse_boxes(t.get(ecot.VISIBLE))) for t in (mine, truth))
            if a and len(a) == len(b) and [n for n, _ in a] == [n for n, _ in b]:
                box.append(np.mean([np.abs(np.subtract(x, y)).mean() for (_, x), (_, y) in zip(a, b)]))
            for name, xy in b:
                size = "small" if xy[2] - xy[0] < SMALL_BOX_PX else "large"
                found[size].append(any(n == name and centre_px(x, xy) <= FOUND_PX for n, x in a))
            if len(out) < k + 8:
                missing += 1
                continue
            pred = acts.decode(out[k + 1:k + 8])
            moves.append((stats.unnormalize(pred)[:3], stats.unnormalize(s.action_norm)[:3]))
            err.append(np.abs(moves[-1][0] - moves[-1][1]))
            grip.append((pred[6] > 0.5) == (s.action_norm[6] > 0.5))
    mean = lambda xs: round(float(np.mean(xs)), 4) if len(xs) else None
    return {"abs_m": mean(err), "gripper_acc": mean(grip), "subtask_acc": mean(subtask),
            "box_px": mean(box), "boxes_scored": len(box), "small_found": mean(found["small"]),
            "large_found": mean(found["large"]), "same_way": same_way(moves),
            "side_acc": {axis: mean(v) for axis, v in sides.items()},
            "no_action": missing, "n": len(steps)}


def heads_error(ckpt_dir: str, data_dir: str, indices: list[int], max_steps: int = 256) -> dict:
    """{"small_found", "large_found", "extra", "box_px", "gripper_px", "same_names", "n"}: the
    layout heads alone (no decoder) on `max_steps` evenly spaced recorded steps, against the
    demonstration's VISIBLE OBJECTS and gripper pixel. found: as `free_running_error`'s; extra:
    the share of the heads' objects with no demonstrated one of that name within FOUND_PX;
    box_px: the mean coordinate error of a found object's box; same_names: the share of steps
    whose list has exactly the demonstration's names."""
    import torch
    from agent.reasoner import ecot
    from agent.reasoner.models.twin import TwinPolicy, preprocess
    from . import data as D
    heads = checkpoint_heads(ckpt_dir)
    model = TwinPolicy.load(ckpt_dir).eval()
    episodes, _ = D.load_steps(data_dir, indices=indices)
    steps = [s for ep in episodes for s in ep]
    steps = [steps[i] for i in np.linspace(0, len(steps) - 1, min(max_steps, len(steps))).astype(int)]
    found: dict[str, list[bool]] = {"small": [], "large": []}
    extra, box, grip, names = [], [], [], []
    with torch.no_grad():
        for s in steps:
            lay = heads.read(model.vision(preprocess(D.decode_image(s.image_jpeg).copy()))[0])
            trace = ecot.parse_trace(s.reasoning)
            truth = ecot.parse_boxes(trace.get(ecot.VISIBLE))
            for name, xy in truth:
                size = "small" if xy[2] - xy[0] < SMALL_BOX_PX else "large"
                near = [b for n, b in lay.objects if n == name and centre_px(b, xy) <= FOUND_PX]
                found[size].append(bool(near))
                if near:
                    best = min(near, key=lambda b: centre_px(b, xy))
                    box.append(float(np.abs(np.subtract(best, xy)).mean()))
            extra += [not any(n == name and centre_px(b, xy) <= FOUND_PX for n, xy in truth)
                      for name, b in lay.objects]
            names.append(sorted(n for n, _ in lay.objects) == sorted(n for n, _ in truth))
            point = ecot.parse_gripper(trace.get(ecot.GRIPPER))
            if point and lay.gripper_px:
                grip.append(float(np.hypot(*np.subtract(lay.gripper_px, point[0]))))
    mean = lambda xs: round(float(np.mean(xs)), 4) if len(xs) else None  # noqa: E731
    return {"small_found": mean(found["small"]), "large_found": mean(found["large"]),
            "extra": mean(extra), "box_px": mean(box), "gripper_px": mean(grip),
            "same_names": mean(names), "n": len(steps)}


def checkpoint_heads(ckpt_dir: str):
    """The checkpoint's layout heads (`heads.OrderedHeads`); a clear error where it has none."""
    from agent.reasoner.models.heads import LayoutHeads
    heads = LayoutHeads.load(ckpt_dir)
    if heads is None:
        raise ValueError(f"heads: {ckpt_dir} has no layout heads (a tower trained with "
                         "--box-weight and --point-weight exports them)")
    return heads


def fitted_head(cls, ckpt_dir: str, heads: bool):
    """The checkpoint's relation or stage head (models/fitted.py) for the free-running check;
    a clear error where it has none or the layout heads are not used."""
    head = cls.load(ckpt_dir) if heads else None
    if head is None:
        raise ValueError(f"{cls.KEY}: needs heads and a {cls.KEY} head in {ckpt_dir} (fit one "
                         f"with `{cls.FIT}`)")
    return head


def checkpoint_encoder(tok, ckpt_dir: str):
    """The training encoder of a twin checkpoint's trace: its order and its GRIPPER POSITION
    points (config.json)."""
    from agent.reasoner.models.load import twin_gripper_points, twin_order
    from . import data as D
    return D.Encoder(tok, twin_order(ckpt_dir), twin_gripper_points(ckpt_dir))


def heads_ids(layout, enc) -> list[int]:
    """What follows the VISIBLE OBJECTS tag when the heads write it: the boxes' ids, then, where
    the checkpoint's order has GRIPPER POSITION next, its tag and the gripper's opening (its
    whole point for a checkpoint trained on one, `enc.gripper_points`)."""
    from agent.reasoner import ecot
    ids = enc.tok.encode(" " + layout.visible_text(), add_special_tokens=False)
    following = enc.order[enc.order.index(ecot.VISIBLE) + 1]
    point = layout.gripper_text() if enc.gripper_points == 1 else layout.gripper_prefix()
    if following == ecot.GRIPPER and point:
        ids += [enc.tag_id[ecot.GRIPPER]] + enc.tok.encode(" " + point, add_special_tokens=False)
    return ids


def same_way(moves) -> dict[str, float | None]:
    """{"x", "y", "z"}: of the steps whose label moves more than MIN_MOVE_M along an axis, the
    share the prediction moves the same way (None: no such step). `moves`: (predicted,
    labelled) translations in metres; the offline twin of the closed loop's agreement."""
    out = {}
    for i, axis in enumerate("xyz"):
        pairs = [(p[i], t[i]) for p, t in moves if abs(t[i]) > MIN_MOVE_M]
        out[axis] = round(float(np.mean([np.sign(p) == np.sign(t) for p, t in pairs])), 3) \
            if pairs else None
    return out


def centre_px(a, b) -> float:
    """The distance (px) between the centres of two [x1, y1, x2, y2] boxes."""
    return float(np.hypot((a[0] + a[2] - b[0] - b[2]) / 2, (a[1] + a[3] - b[1] - b[3]) / 2))


def _proprio_dims(model) -> tuple[int, ...]:
    """observation.state's dims the model takes as input (none for a policy without them)."""
    from agent.reasoner.proprio import OBSERVATION_STATE_DIMS
    return OBSERVATION_STATE_DIMS if model.cfg.proprio_dims else ()


def episode_indices(data_dir: str, spec: str) -> list[int]:
    """`spec` (a python slice of episode indices, "-8:", or a comma list, "288,310") -> the
    indices of the episodes recorded in `data_dir`."""
    from .data import episode_files
    n = len(episode_files(data_dir))
    if ":" in spec:
        lo, _, hi = spec.partition(":")
        return list(range(n))[slice(int(lo) if lo else None, int(hi) if hi else None)]
    return [int(x) for x in spec.split(",") if x.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", default="-8:",
                   help="a python slice of episode indices (-8:) or a comma list (288,310,340)")
    p.add_argument("--max-steps", type=int, default=0, help="steps scored (0: 256, --free 48)")
    p.add_argument("--free", action="store_true",
                   help="free-running: the model writes its own trace before the action")
    p.add_argument("--force-upto", default=None, metavar="TAG",
                   help="with --free: the demonstration's trace up to and including TAG "
                        "(e.g. 'VISIBLE OBJECTS:'), the model writes the rest")
    p.add_argument("--first-steps", type=int, default=0, metavar="N",
                   help="with --free: score only each episode's first N steps (near the ready "
                        "pose, a closed loop's first moves)")
    p.add_argument("--flip-sides", action="store_true",
                   help="with --free and --force-upto the boxes or later: score side-flipped "
                        "traces (the target's box mirrored about the gripper's column), "
                        "whether the side word follows the written numbers")
    p.add_argument("--flip-full", action="store_true",
                   help="with --flip-sides: the gripper's next points mirrored too, as "
                        "--side-flip-full trains")
    p.add_argument("--heads", action="store_true",
                   help="the checkpoint's layout heads alone against the demonstrations' boxes "
                        "and gripper pixel; with --free: they write VISIBLE OBJECTS and the "
                        "gripper's first point, as the reasoner does with them")
    p.add_argument("--relation", action="store_true",
                   help="with --free --heads: the checkpoint's relation head opens MOVE "
                        "REASONING (the subtask's object's side of the gripper), as the reasoner "
                        "does with it")
    p.add_argument("--stage", action="store_true",
                   help="with --free --heads: the checkpoint's stage head writes SUBTASK "
                        "REASONING and SUBTASK, as the reasoner does with it")
    args = p.parse_args(argv)
    if args.first_steps < 0:
        p.error(f"--first-steps {args.first_steps}: must be >= 0 (0: every step)")
    import pyarrow  # noqa: F401  (fail early without the dataset reader)
    idx = episode_indices(args.data, args.episodes)
    if args.flip_sides and not args.free:
        p.error("--flip-sides scores the free-running check: add --free and --force-upto")
    if args.flip_full and not args.flip_sides:
        p.error("--flip-full is a kind of --flip-sides: add --flip-sides")
    if args.relation and not (args.free and args.heads):
        p.error("--relation opens the free-running check's MOVE REASONING: add --free --heads")
    if args.stage and not (args.free and args.heads):
        p.error("--stage writes the free-running check's SUBTASK: add --free --heads")
    if args.free:
        try:
            print(json.dumps(free_running_error(args.checkpoint, args.data, idx,
                                                args.max_steps or 48, force_upto=args.force_upto,
                                                first_steps=args.first_steps,
                                                flip_sides=args.flip_sides,
                                                flip_full=args.flip_full,
                                                heads=args.heads,
                                                relation=args.relation,
                                                stage=args.stage)))
        except ValueError as e:
            p.error(str(e))
    elif args.heads:
        try:
            print(json.dumps(heads_error(args.checkpoint, args.data, idx, args.max_steps or 256)))
        except ValueError as e:
            p.error(str(e))
    else:
        print(json.dumps(action_error(args.checkpoint, args.data, idx, args.max_steps or 256)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
