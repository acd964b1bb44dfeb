"""`ecot-agent twin ...`: the MuJoCo twin on its own (serve), its tasks and suites, the scripted
expert's evaluation, the demonstration recorder and the reasoning statistics."""

from __future__ import annotations

import json
import os

from .common import CommandError


def add_commands(sub) -> None:
    p = sub.add_parser("twin", help="the MuJoCo twin: serve it, list tasks, evaluate the expert, "
                                    "record demonstrations, reasoning statistics")
    tsub = p.add_subparsers(dest="twin_command", metavar="ACTION", required=True)
    serve = tsub.add_parser("serve", help="serve the twin as franka-node does, and its camera")
    serve.add_argument("--config", required=True)
    serve.set_defaults(func=_serve)
    tasks = tsub.add_parser("tasks", help="list the twin's suites and tasks")
    tasks.add_argument("--json", action="store_true")
    tasks.set_defaults(func=_tasks)
    workers = min(2, os.cpu_count() or 1)
    ev = tsub.add_parser("eval-expert", help="the scripted expert's success rate per suite "
                                             "(in process, faster than real time)")
    ev.add_argument("--suite", default="all", help="a suite name, or `all` (the training suites)")
    ev.add_argument("--episodes", type=int, default=50, help="per suite")
    ev.add_argument("--workers", type=int, default=workers)
    ev.add_argument("--seed", type=int, default=0, help="seed of each suite's first episode")
    ev.add_argument("--noise", action="store_true", help="with noise injection")
    ev.add_argument("--no-turn", action="store_true", help=NO_TURN_HELP)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=_eval_expert)
    rec = tsub.add_parser("record", help="record ECoT-annotated demonstrations (LeRobot v2.1 "
                                         "layout + OpenVLA dataset_statistics.json)")
    rec.add_argument("--suite", default="all")
    rec.add_argument("--episodes", type=int, default=125, help="per suite")
    rec.add_argument("--out", required=True, help="the dataset directory (resumed if it exists)")
    rec.add_argument("--workers", type=int, default=workers)
    rec.add_argument("--noise", type=float, default=0.3,
                     help="fraction of episodes with noise injection (perturb and recover)")
    add_noise_kind_argument(rec)
    rec.add_argument("--seed", type=int, default=1000)
    rec.add_argument("--width", type=int, default=640, help="camera width, px")
    rec.add_argument("--height", type=int, default=480, help="camera height, px")
    rec.add_argument("--name", default="twin_demos", help="the dataset's key in the statistics")
    rec.add_argument("--physics-hz", type=int, default=500,
                     help="physics rate while recording (the twin serves at 1000)")
    rec.add_argument("--no-turn", action="store_true", help=NO_TURN_HELP)
    rec.add_argument("--down-first", action="store_true", help=DOWN_FIRST_HELP)
    rec.add_argument("--hover-labels", action="store_true", help=HOVER_LABELS_HELP)
    rec.add_argument("--step-hand-labels", action="store_true", help=STEP_HAND_LABELS_HELP)
    rec.add_argument("--grasp-xy-m", type=float, default=0.0, metavar="M", help=GRASP_XY_HELP)
    rec.add_argument("--no-progress", action="store_true")
    add_policy_arguments(rec)
    rec.set_defaults(func=_record)
    st = tsub.add_parser("stats", help="per-tag update ratio and token length of a dataset's "
                                       "reasoning (the Fast ECoT paper's figure)")
    st.add_argument("dir")
    st.add_argument("--json", action="store_true")
    st.add_argument("--plot", metavar="OUT.png")
    st.add_argument("--tokenizer", default="auto",
                    help="auto | twin | whitespace | a checkpoint directory")
    st.set_defaults(func=_stats)
    train = tsub.add_parser("train", help="train the twin ECoT policy on recorded demonstrations "
                                          "(CPU; progress bar, checkpoints, --resume)")
    from ..training.cli import add_arguments as add_train_arguments
    from ..training.cli import run as run_train
    add_train_arguments(train)
    train.set_defaults(func=run_train)


NO_TURN_HELP = ("the expert keeps the ready pose's yaw instead of turning the hand to the "
                "object's (sim_twin.expert.ExpertParams.turn)")
DOWN_FIRST_HELP = ("the expert approaches down first: straight down to the hover height, then "
                   "over the object at it (sim_twin.expert.ExpertParams.down_first)")
HOVER_LABELS_HELP = ("while approaching, MOVE REASONING names \"below\" only while the TCP is "
                     "above the expert's hover height over the object, not the object's own side "
                     "(sim_twin.annotate.Labeler's hover_m; twin-v2's data is without it)")
GRASP_XY_HELP = ("the expert closes the hand once it is this close to the object's centre "
                 "horizontally, low enough (sim_twin.expert.ExpertParams.grasp_xy_m; 0: its "
                 "8 mm waypoint check alone, as every recording before session 44)")
STEP_HAND_LABELS_HELP = ("MOVE names \"close gripper\" / \"open gripper\" only on the step "
                         "whose own action changes the hand, not on the two before it as ECoT's "
                         "window does (sim_twin.annotate.move_vector's step_hand; twin-v3's data "
                         "has it, twin-v2's not)")


def add_noise_kind_argument(parser) -> None:
    """`--noise-kind` (sim_twin.rollout.NOISE_KINDS; named here so the CLI needs no MuJoCo)."""
    parser.add_argument("--noise-kind", default="bursts",
                        choices=("bursts", "drift", "start", "descent", "descent-wide"),
                        help="bursts: short pushes in free space (default); drift: longer steady "
                             "offsets in every moving phase, the descent and the carry included, "
                             "the expert's phase read from the state; start: one push off the "
                             "ready pose from the first step, then the expert's recovery; "
                             "descent: sideways pushes in the descent, the expert correcting "
                             "on the way down; descent-wide: the same, pushes of 2.5-4 cm a "
                             "step (the descent's 1-2 cm)")


def add_policy_arguments(parser) -> None:
    """`twin record`'s DAgger options (sim_twin.record's own CLI takes them from here), with
    `sim_twin.relabel.PolicySpec`'s defaults (that module imports numpy only)."""
    from sim_twin.relabel import PolicySpec
    parser.add_argument("--policy", metavar="CKPT", default="",
                        help="record this twin policy's rollouts relabelled by the expert "
                             "(DAgger) instead of the expert's demonstrations")
    parser.add_argument("--policy-mode", default=PolicySpec.mode, help="with --policy: its scheduler")
    parser.add_argument("--expert-prob", type=float, default=PolicySpec.expert_prob,
                        help="with --policy: the share of steps the expert's action is executed")
    parser.add_argument("--stage-s", type=float, default=PolicySpec.stage_s,
                        help="with --policy: the rollout's length per stage, simulated seconds")
    parser.add_argument("--force-upto", default=PolicySpec.force_upto, metavar="TAG",
                        help="with --policy, a diagnostic: the expert's own reasoning up to and "
                             "including TAG (e.g. 'VISIBLE OBJECTS:'), the policy writes the "
                             "rest and acts")
    parser.add_argument("--policy-rotation", default=PolicySpec.rotation,
                        choices=("auto", "policy", "hold"),
                        help="with --policy: the executed rotation, as the agent's "
                             "policy.rotation (auto: held for a position-only checkpoint)")
    parser.add_argument("--layout-memory", type=int, default=PolicySpec.layout_memory_frames,
                        metavar="FRAMES",
                        help="with --policy: the agent's policy.layout_memory_frames (0: off)")
    parser.add_argument("--stage-confirm-steps", type=int, default=PolicySpec.stage_confirm_steps,
                        metavar="FRAMES",
                        help="with --policy: the agent's policy.stage_confirm_steps (1: no hold)")
    parser.add_argument("--hand-hold-steps", type=int, default=PolicySpec.hand_hold_steps,
                        metavar="STEPS",
                        help="with --policy: the agent's policy.hand_hold_steps (0 or 1: off)")
    parser.add_argument("--heads-shift-px", type=int, default=PolicySpec.heads_shift_px,
                        metavar="PX",
                        help="with --policy: the agent's policy.heads_shift_px (the layout heads "
                             "read over 4 copies of the frame moved PX pixels diagonally; 0: off)")
    parser.add_argument("--policy-latency-s", type=float, default=PolicySpec.latency_s,
                        metavar="S",
                        help="with --policy: each action is applied S simulated seconds after "
                             "its frame, as through the agent on a CPU (the arm goes on meanwhile; "
                             "0: on the frame's own tick)")
    parser.add_argument("--policy-settle-s", type=float, default=PolicySpec.settle_s,
                        metavar="S",
                        help="with --policy: the next frame at least S seconds after the "
                             "action is applied, as the agent's policy.settle_s")


def _twin_module(name: str):
    import importlib
    try:
        return importlib.import_module(f"sim_twin.{name}")
    except ModuleNotFoundError as e:
        if e.name in ("mujoco", "gymnasium_robotics", "pyarrow"):
            raise CommandError(f"the twin needs {e.name}: pip install 'fast-ecot-agent[sim]'") from None
        raise


def _serve(args) -> int:
    return _twin_module("serve").main(["--config", args.config])


def _tasks(args) -> int:
    suites, tasks = _twin_module("suites"), _twin_module("tasks")
    listing = {"legacy": {n: t.instruction for n, t in tasks.LEGACY_TASKS.items()}}
    for name, suite in suites.SUITES.items():
        listing[name] = {t.name: t.instruction for t in suite.tasks}
    if args.json:
        print(json.dumps(listing, indent=2))
        return 0
    for group, entries in listing.items():
        print(f"{group}:")
        for name, instruction in entries.items():
            print(f"  {name}: {instruction}")
    return 0


def _known_suite(name: str) -> None:
    suites = _twin_module("suites")
    if name != "all" and name not in suites.SUITES:
        raise CommandError(f"unknown suite {name!r}; known: all, {', '.join(suites.SUITES)}")


def _eval_expert(args) -> int:
    _known_suite(args.suite)
    _twin_module("serve").choose_gl()
    report = _twin_module("evaluate").evaluate(args.suite, args.episodes, args.workers,
                                               args.seed, args.noise, turn=not args.no_turn)
    if args.json:
        print(json.dumps(report))
    else:
        for name, s in report["suites"].items():
            print(f"{name:14s} {s['success_rate']:.3f} over {s['episodes']} episodes"
                  + (f"  failed: {', '.join(s['failures'])}" if s["failures"] else ""))
        print(f"{report['wall_s']} s wall, {report['realtime_factor']}x real time")
    return 0


def _record(args) -> int:
    _known_suite(args.suite)
    try:
        policy = _twin_module("record").policy_spec(args)
        _twin_module("expert").check_grasp_xy(args.grasp_xy_m)
    except ValueError as e:
        raise CommandError(str(e)) from None
    _twin_module("serve").choose_gl()
    report = _twin_module("record").record(
        args.suite, args.episodes, args.out, args.workers, args.width, args.height,
        noise_fraction=args.noise, seed0=args.seed, name=args.name, progress=not args.no_progress,
        physics_hz=args.physics_hz, policy=policy, turn=not args.no_turn,
        noise_kind=args.noise_kind, down_first=args.down_first, hover_labels=args.hover_labels,
        step_hand_labels=args.step_hand_labels, grasp_xy_m=args.grasp_xy_m)
    print(f"recorded {report['episodes_written']} demonstrations ({report['frames_written']} "
          f"steps) in {report['wall_s']} s: {report['episodes_per_min']} demos/min, "
          f"{report['frames_per_s']} steps/s; 500 demos would take "
          f"{report['projected_500_demos_min']} min at this rate "
          f"({report['projected_500_demos_free_cores_min']} min on {args.workers} free cores: "
          f"{report['cpu_s_per_demo']} CPU-s a demo); {report['episodes_total']} in {args.out}, "
          f"{report['bytes'] / 1e6:.1f} MB")
    if report["skipped"]:
        print(f"skipped (the expert failed every retry): {', '.join(report['skipped'])}")
    if "policy_success_rate" in report:
        reached = ", ".join(f"{phase} {share:.0%}" for phase, share
                            in report["policy_phases_reached"].items())
        print(f"the policy's rollouts solved {report['policy_success_rate']:.0%} of these episodes "
              f"(the expert acting on {args.expert_prob:.0%} of the steps); the share that "
              f"reached each expert phase: {reached}")
    return 0


def _stats(args) -> int:
    from pathlib import Path
    if not Path(args.dir, "meta", "info.json").is_file():
        raise CommandError(f"{args.dir}: not a twin dataset (no meta/info.json); "
                           "record one with `ecot-agent twin record`")
    dataset, rs = _twin_module("dataset"), _twin_module("reasoning_stats")
    tokenize, tokenizer = rs.tokenizer_seam(args.tokenizer)
    stats = rs.reasoning_stats(dataset.load_reasoning(args.dir), tokenize)
    stats["tokenizer"] = tokenizer
    if args.plot:
        rs.plot(stats, args.plot, f"{Path(args.dir).name}: {stats['episodes']} episodes, "
                                  f"{stats['steps']} steps")
    if args.json:
        print(json.dumps(stats))
        return 0
    print(f"{stats['episodes']} episodes, {stats['steps']} steps; tokens: {tokenizer}")
    print(f"{'tag':20s} {'update ratio':>18s} {'tokens':>16s}")
    for tag, s in stats["tags"].items():
        print(f"{tag:20s} {s['update_ratio_mean']:8.3f} ± {s['update_ratio_std']:<7.3f} "
              f"{s['tokens_mean']:7.1f} ± {s['tokens_std']:<6.1f}")
    return 0
