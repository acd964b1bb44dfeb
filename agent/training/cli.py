"""`python -m agent.training` (and `ecot-agent twin train`): train the twin policy on a CPU."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

from agent.reasoner import ecot

from .loop import TrainConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True,
                   help="demonstrations directory (ecot-agent twin record), or a comma list "
                        "DIR,DIR2*K: DIR2's training episodes K times; actions are normalised "
                        "with the first directory's statistics")
    p.add_argument("--out", required=True, help="run directory (checkpoints, log, export/)")
    p.add_argument("--steps", type=int, default=TrainConfig.steps, help="total optimiser steps")
    p.add_argument("--resume", action="store_true", help="continue from OUT/state.pt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--warmup", type=int, default=TrainConfig.warmup)
    p.add_argument("--action-weight", type=float, default=TrainConfig.action_weight)
    p.add_argument("--stale-prob", type=float, default=TrainConfig.stale_prob,
                   help="share of action-only examples conditioned on an earlier step's trace")
    p.add_argument("--threads", type=int, default=TrainConfig.threads)
    p.add_argument("--precision", choices=PRECISIONS, default="auto",
                   help="the autocast: bf16 or fp32; auto: bf16 where the CPU computes it "
                        "natively (AVX512-BF16, AMX), else fp32 (emulated bf16 is several times "
                        "slower)")
    p.add_argument("--no-bf16", action="store_true", help="the same as --precision fp32")
    p.add_argument("--log-every", type=int, default=TrainConfig.log_every)
    p.add_argument("--ckpt-every", type=int, default=TrainConfig.ckpt_every)
    p.add_argument("--val-episodes", type=int, default=TrainConfig.val_episodes)
    p.add_argument("--max-episodes", type=int, default=0, help="0: all")
    p.add_argument("--hidden", type=int, default=TrainConfig.hidden)
    p.add_argument("--layers", type=int, default=TrainConfig.layers)
    p.add_argument("--vision-stem", choices=("conv", "patch"), default=TrainConfig.vision_stem,
                   help="patch: linear ViT patches (64 image tokens; twin-v1); conv: a small "
                        "CNN (49)")
    p.add_argument("--shift-px", type=int, default=TrainConfig.shift_px,
                   help="augmentation: random image shift up to this many pixels (0: none)")
    p.add_argument("--brightness", type=float, default=TrainConfig.brightness,
                   help="augmentation: brightness factor 1 +- this (0: none)")
    p.add_argument("--shift-labels", action="store_true",
                   help="with --shift-px: move the trace's boxes and gripper points with the "
                        "shifted image")
    p.add_argument("--init-from", default="", metavar="CKPT",
                   help="start from a twin checkpoint: its decoder and tokenizer, and its vision "
                        "tower where the shapes match")
    p.add_argument("--box-weight", type=float, default=TrainConfig.box_weight,
                   help="auxiliary box loss: the vision tower's tokens classify which object's "
                        "VISIBLE OBJECTS box, or the gripper's pixel, covers each patch (0: off)")
    p.add_argument("--point-weight", type=float, default=TrainConfig.point_weight,
                   help="auxiliary point loss: each image token regresses where the objects' box "
                        "centres and the gripper's pixel near it are, to a fraction of a patch "
                        "(0: off)")
    p.add_argument("--state-weight", type=float, default=TrainConfig.state_weight,
                   help="auxiliary state loss: the vision tower's tokens regress the TCP's "
                        "position and the gripper's opening (0: off)")
    p.add_argument("--proprio", action="store_true",
                   help="the policy also takes the arm's TCP x, y, z and the hand's opening "
                        "(observation.state), one embedding after the image's; at run time the "
                        "reasoning worker reads them from the executor's status")
    p.add_argument("--proprio-noise-m", type=float, default=TrainConfig.proprio_noise_m,
                   help="with --proprio: Gaussian noise (m) on the TCP position input in training")
    p.add_argument("--image-pos", action="store_true",
                   help="add a learned embedding of each image token's grid place to the "
                        "decoder's image inputs (where each patch is; the rotary positions do "
                        "not carry it)")
    p.add_argument("--side-weight", type=float, default=TrainConfig.side_weight,
                   help="training-loss weight of MOVE REASONING's side words (the token telling "
                        "left from right, behind from in front, below from above; 1: as any "
                        "trace token)")
    p.add_argument("--relation-weight", type=float, default=TrainConfig.relation_weight,
                   help="training-loss weight of the tokens of MOVE REASONING that decide which "
                        "sides its relation names (\"to\" of \"to the left of\", \",\" and "
                        "\" and\" after a phrase, \"at\"; 1: as any trace token)")
    p.add_argument("--number-embed", type=float, default=TrainConfig.number_embed,
                   metavar="SCALE",
                   help="add to each number token's embedding (\"156\", \"Ġ156\") the sines "
                        "and cosines of its value, SCALE times the rows' mean norm, so a "
                        "pixel's order is linear in its embedding (0: off)")
    p.add_argument("--number-sigma", dest="number_sigma_px", type=float,
                   default=TrainConfig.number_sigma_px, metavar="PX",
                   help="train the boxes' and the gripper's points' number tokens toward a "
                        "Gaussian PX pixels wide over the neighbouring values, so a near miss "
                        "costs less than a far one (0: off, the plain cross-entropy)")
    p.add_argument("--side-flip", type=float, default=TrainConfig.side_flip, metavar="P",
                   help="the share of examples whose written trace has the target's box mirrored "
                        "about the gripper's column and the left/right side word swapped to "
                        "match, trained up to that word: the side read off the two points, not "
                        "the image (needs --order gripper-first; 0: off)")
    p.add_argument("--side-flip-full", action="store_true",
                   help="with --side-flip: mirror the rest of the flipped examples' sideways "
                        "world too (the gripper's next points, left/right in the move, the "
                        "action's y) and train all of their trace but the mirrored box")
    p.add_argument("--gripper-points", type=int, default=TrainConfig.gripper_points, metavar="N",
                   help="keep GRIPPER POSITION's first N points (1: the gripper's place alone, "
                        "which a checkpoint's layout heads then write whole; 0: all)")
    p.add_argument("--order", choices=tuple(ecot.ORDERS), default=TrainConfig.order,
                   help="the trace's order of reasoning steps: bridge (ECoT's), or gripper-first "
                        "(GRIPPER POSITION right after VISIBLE OBJECTS, before the reasoning about "
                        "the move); the checkpoint records it for the reasoner")
    p.add_argument("--vision-only", action="store_true",
                   help="train the vision tower alone on the auxiliary heads (needs a --box-, "
                        "--point- or --state-weight > 0); no decoder pass, so a larger "
                        "--batch-size and many epochs are cheap; the export keeps the decoder "
                        "of --init-from")
    p.add_argument("--freeze-vision", action="store_true",
                   help="keep the vision tower as --init-from has it (a --vision-only run's "
                        "export); the auxiliary heads are off, but with --vision-only only they "
                        "train, on the fixed tower, from its layout heads where it has them")
    p.add_argument("--stop-after", type=int, default=0,
                   help="stop after this many steps in this invocation (state saved; continue "
                        "with --resume); the schedule still spans --steps")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def config_from_args(args) -> TrainConfig:
    names = {f.name for f in fields(TrainConfig)}
    kw = {k: v for k, v in vars(args).items() if k in names}
    return TrainConfig(**kw, bf16=use_bf16(getattr(args, "precision", "auto"), args.no_bf16))


PRECISIONS = ("auto", "bf16", "fp32")


def use_bf16(precision: str, no_bf16: bool = False) -> bool:
    """--precision (and the older --no-bf16) -> whether to autocast to bf16; ValueError for a
    contradiction or an unknown name."""
    if precision not in PRECISIONS:
        raise ValueError(f"--precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    if no_bf16:
        if precision == "bf16":
            raise ValueError("--precision bf16 and --no-bf16 contradict each other: pass one")
        return False
    if precision == "auto":
        from .loop import native_bf16
        return native_bf16()
    return precision == "bf16"


def _tokenizer(out: Path, episodes, resume: bool, init_from: str = ""):
    from transformers import PreTrainedTokenizerFast
    from agent.reasoner.tokenizer import build_tokenizer
    from .data import tokenizer_texts
    tdir = out / "tokenizer"
    if (tdir / "tokenizer.json").exists():
        return PreTrainedTokenizerFast.from_pretrained(tdir)
    if resume:
        raise FileNotFoundError(f"--resume: no {tdir}; start without --resume")
    if init_from:
        if not (Path(init_from) / "tokenizer.json").exists():
            raise FileNotFoundError(f"--init-from {init_from}: no tokenizer.json there")
        tok = PreTrainedTokenizerFast.from_pretrained(init_from)
        tok.save_pretrained(tdir)
        return tok
    tok = build_tokenizer(texts=tokenizer_texts(episodes))
    tok.save_pretrained(tdir)
    return tok


def _append(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def run(args) -> int:
    from tqdm import tqdm
    from .data import load_data
    from .loop import Trainer, by_tag
    from .report import plot_loss
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        print(str(e), file=sys.stderr)
        return 2
    out = Path(cfg.out)
    if (out / "state.pt").exists() and not args.resume:
        print(f"{out}/state.pt exists: pass --resume to continue, or choose another --out",
              file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    t_load = time.monotonic()
    counts = None
    if args.resume and (out / "episodes.json").exists():  # the same episodes as the first start
        saved = json.loads((out / "episodes.json").read_text())
        counts = saved.get("per_directory", [saved["n_episodes"]])
    try:
        episodes, stats, weights, counts = load_data(cfg.data, cfg.max_episodes or None, counts)
    except ValueError as e:
        print(str(e), file=sys.stderr)
        return 2
    (out / "episodes.json").write_text(json.dumps({"n_episodes": len(episodes),
                                                   "per_directory": counts}))
    tok = _tokenizer(out, episodes, args.resume, cfg.init_from)
    try:  # the combinations the Trainer refuses, and a state.pt of another run's heads
        trainer = Trainer(cfg, episodes, stats, tok, weights=weights)
        resumed = args.resume and trainer.load_state()
    except ValueError as e:
        print(str(e), file=sys.stderr)
        return 2
    log_path = out / "log.jsonl"
    if not resumed:
        log_path.unlink(missing_ok=True)
        (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2))
    else:  # the arguments of every resume are kept (a changed --steps re-times the cosine)
        _append(log_path, {"step": trainer.step, "resume": asdict(cfg), "time": time.time()})
    print(f"{len(episodes)} episodes ({trainer.n_train_steps} training steps, "
          f"{len(trainer.val)} held out), {trainer.n_params / 1e6:.2f} M parameters, "
          f"{'bf16' if cfg.bf16 else 'fp32'}, loaded in {time.monotonic() - t_load:.0f} s; "
          + (f"resumed at step {trainer.step}" if resumed else
             f"initialised from {cfg.init_from} ({', '.join(trainer.init_parts)})"
             if trainer.init_parts else "from scratch")
          + (f"; {trainer.number_tokens} number tokens given their value's waves"
             if trainer.number_tokens and not resumed else ""), flush=True)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    import torch
    sums, counts = torch.zeros(9), torch.zeros(9)
    acc_loss, acc_n, acc_tokens, t_win = 0.0, 0, 0, time.monotonic()
    aux: list[dict] = []
    bar = tqdm(total=cfg.steps, initial=trainer.step, disable=args.no_progress, unit="step",
               dynamic_ncols=True)
    stop_at = trainer.step + args.stop_after if args.stop_after else cfg.steps
    while trainer.step < min(cfg.steps, stop_at) and not stop["now"]:
        loss, s, c, tokens = trainer.train_step()
        sums, counts = sums + s, counts + c
        acc_loss, acc_n, acc_tokens = acc_loss + loss, acc_n + 1, acc_tokens + tokens
        if trainer.last_aux:
            aux.append(trainer.last_aux)
        bar.update(1)
        if trainer.step % cfg.log_every == 0 or trainer.step == cfg.steps:
            dt = time.monotonic() - t_win
            row = {"step": trainer.step, "loss": round(acc_loss / acc_n, 4),
                   "lr": round(trainer.opt.param_groups[0]["lr"], 6),
                   "tokens_per_s": round(acc_tokens / dt), "loss_by_tag": by_tag(sums, counts),
                   "time": time.time()}
            for key in (aux[0] if aux else {}):
                row[key] = round(sum(a[key] for a in aux) / len(aux), 4)
            aux.clear()
            _append(log_path, row)
            bar.set_postfix(loss=row["loss"], act=row["loss_by_tag"].get("ACTION"),
                            tok_s=row["tokens_per_s"])
            sums, counts = torch.zeros(9), torch.zeros(9)
            acc_loss, acc_n, acc_tokens, t_win = 0.0, 0, 0, time.monotonic()
        if trainer.step % cfg.ckpt_every == 0 or trainer.step == cfg.steps:
            _checkpoint(trainer, log_path, out, plot_loss)
            t_win = time.monotonic()
    bar.close()
    if stop["now"] or trainer.step < cfg.steps:
        _checkpoint(trainer, log_path, out, plot_loss)
        print(f"stopped at step {trainer.step}: state saved, continue with --resume", flush=True)
        return 0
    print(f"done: step {trainer.step}; weights in {out / 'export'}", flush=True)
    return 0


def _checkpoint(trainer, log_path: Path, out: Path, plot_loss) -> None:
    val = trainer.validate()
    if val:
        _append(log_path, {"step": trainer.step, **val, "time": time.time()})
    trainer.save_state()
    trainer.export()
    plot_loss(log_path, out / "loss.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent.training", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))
