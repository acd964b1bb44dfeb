"""The demonstration recorder: the scripted expert in closed loop, in process and faster than real
time, over worker processes; each policy step renders the camera (one pass at the camera size,
JPEG-encoded as the twin's camera does, then decoded and resized to 224x224 exactly as the
reasoner's `frames.to_rgb224` does), and each successful episode is labelled with ECoT
reasoning (`annotate`) and written by the parent, in order (`dataset.DatasetWriter`).

    python -m sim_twin.record --suite all --episodes 125 --out /work/data/twin-demos

Episode i of a suite runs task i mod n_tasks with seed `seed0 + i` (recording seeds start at
1000, apart from the evaluation's 0..); a seed whose episode fails is replaced by
seed + 100000 k. A fraction of the episodes (`--noise`) runs with noise injection.
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.reasoner.proprio import gripper_open01

from .agreement import agreement
from .dataset import IMAGE_224_KEY, IMAGE_KEY, DatasetWriter, EpisodeData
from .expert import PHASES
from .suites import resolve_suites

# The recorder's physics rate: 500 Hz (the twin's config allows 500..; it serves at 1000) halves
# the physics cost; the expert's success and the controller's tracking are the same.
PHYSICS_HZ = 500
POLICY_HZ = 5.0  # Bridge's control rate
RECORD_SEED0 = 1000
RETRIES = 4
JPEG_224_QUALITY = 95


@dataclass(frozen=True)
class RecordJob:
    index: int  # the episode's index in the dataset
    suite: str
    task: str
    seed: int
    noise: bool
    turn: bool = True  # the expert's ExpertParams.turn
    noise_kind: str = "bursts"  # rollout.NOISE_KINDS
    down_first: bool = False  # the expert's ExpertParams.down_first
    hover_labels: bool = False  # annotate.Labeler's hover_m: the expert's hover height
    step_hand_labels: bool = False  # annotate.Labeler's step_hand: MOVE's hand from this step
    grasp_xy_m: float = 0.0  # the expert's ExpertParams.grasp_xy_m (0: its at_m alone)


def plan_jobs(suite_name: str, episodes: int, seed0: int = RECORD_SEED0,
              noise_fraction: float = 0.3, turn: bool = True,
              noise_kind: str = "bursts", down_first: bool = False,
              hover_labels: bool = False, step_hand_labels: bool = False,
              grasp_xy_m: float = 0.0) -> list[RecordJob]:
    """`episodes` per suite, interleaved across suites (so a partial run covers all of them)."""
    suites = resolve_suites(suite_name)
    jobs = []
    for i in range(episodes):
        for s in suites:
            noise = bool(np.random.default_rng(seed0 + i).random() < noise_fraction)
            jobs.append(RecordJob(len(jobs), s.name, s.tasks[i % len(s.tasks)].name, seed0 + i,
                                  noise, turn, noise_kind, down_first, hover_labels,
                                  step_hand_labels, grasp_xy_m))
    return jobs


class _Worker:
    """Per-process state: the model, a renderer, the camera settings; the policy when the
    recording relabels policy rollouts."""

    def __init__(self, width: int, height: int, jpeg_quality: int, physics_hz: int,
                 policy=None):
        from .relabel import load_reasoner
        self.policy, self.reasoner = policy, None
        if policy is not None:  # before the GL context (relabel.load_reasoner)
            import torch
            torch.set_num_threads(1)  # the workers are the parallelism
            self.reasoner = load_reasoner(policy)
        from .camera import Offscreen
        from .scene import CAMERA_NAME, build_model
        self.width, self.height, self.quality = width, height, jpeg_quality
        self.model = build_model(physics_hz, width, height)
        self.offscreen = Offscreen(self.model, width, height, CAMERA_NAME)


_W: _Worker | None = None


def _init(width: int, height: int, jpeg_quality: int, physics_hz: int, policy=None) -> None:
    global _W
    # One rasteriser thread per worker: the workers are the parallelism (before GL loads).
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from .serve import choose_gl
    choose_gl()
    _W = _Worker(width, height, jpeg_quality, physics_hz, policy)


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _image_stats(frames: np.ndarray) -> dict:
    x = frames[:, ::4, ::4].reshape(-1, 3) / 255.0
    per = lambda v: [[[float(c)]] for c in v]  # LeRobot's (c, 1, 1)
    return {"mean": per(x.mean(0)), "std": per(x.std(0)), "min": per(x.min(0)),
            "max": per(x.max(0)), "count": [int(len(frames))]}


def record_job(job: RecordJob) -> tuple[RecordJob, EpisodeData | None, dict]:
    """One demonstration (retrying failed seeds), or None; and its timing. A relabelled policy
    rollout is kept whether it succeeds or not (its labels are the expert's either way)."""
    started, cpu = time.perf_counter(), time.process_time()
    for k in range(1 if _W.policy is not None else RETRIES + 1):
        ep = _record(job, job.seed + 100000 * k)
        if ep is not None:
            break
    return job, ep, {"wall_s": time.perf_counter() - started, "cpu_s": time.process_time() - cpu,
                     "retries": k}


def _record(job: RecordJob, seed: int) -> EpisodeData | None:
    from agent.reasoner.frames import to_rgb224
    from .annotate import Camera, Labeler, StepRecord
    from .expert import Expert, ExpertParams
    from .rollout import NOISE_KINDS, StreamParams, run_episode
    from .scene import CAMERA_FOVY_DEG
    from .sim import TwinSim
    from .tasks import get_task
    w = _W
    task = get_task(job.task)
    sim = TwinSim(w.model, task, seed)
    expert = Expert(ExpertParams(turn=job.turn, down_first=job.down_first,
                                 grasp_xy_m=job.grasp_xy_m))
    jpegs, jpegs224, frames224, states, labels, executed, records, phases = ([] for _ in range(8))

    last = [None, b"", None]  # the step rendered last: its camera JPEG and its 224 px image

    def render(step) -> tuple[bytes, np.ndarray]:
        """This step's frame, rendered once (the policy acts on it, the recorder writes it)."""
        if last[0] != step:
            rgb, _ = w.offscreen.render(sim.data, depth=False)
            blob = _jpeg(rgb, w.quality)
            last[:] = step, blob, to_rgb224("jpeg", blob, w.width, w.height)
        return last[1], last[2]

    def observe(step, state, label, action):
        blob, small = render(step)
        jpegs.append(blob)
        frames224.append(small)
        jpegs224.append(_jpeg(small, JPEG_224_QUALITY))
        states.append(_proprio(state))
        labels.append(np.asarray(label, np.float32))
        executed.append(np.asarray(action, np.float32))
        phases.append(expert.phase)
        records.append(StepRecord(np.asarray(state.ee_pose[:3]), dict(state.objects),
                                  np.asarray(label, float), expert.phase, expert.stage))

    ep = sim.episode
    camera = Camera(ep.camera_pos_m, ep.camera_look_at_m, CAMERA_FOVY_DEG, w.width, w.height)
    labeler = Labeler(ep, camera, task.extra.get("target", ""),
                      hover_m=expert.params.hover_m if job.hover_labels else None,
                      step_hand=job.step_hand_labels)

    def oracle(step, state, label) -> str:
        """The expert's trace for the state reached (MOVE from this label alone)."""
        record = StepRecord(np.asarray(state.ee_pose[:3]), dict(state.objects),
                            np.asarray(label, float), expert.phase, expert.stage)
        return labeler.label(records[-1:] + [record], planned_path=True)[-1]

    actor = None
    if w.policy is not None:
        from .relabel import PolicyActor
        actor = PolicyActor(w.reasoner, w.policy, task.instruction, seed,
                            lambda step: render(step)[1], oracle)
    limit_s = (w.policy.stage_s if actor is not None else 40.0) * len(task.stages)
    noisy = job.noise and actor is None  # a policy rollout is perturbed by the policy
    result = run_episode(sim, expert, max_sim_s=limit_s, params=StreamParams(policy_hz=POLICY_HZ),
                         noise=NOISE_KINDS[job.noise_kind]() if noisy else None,
                         observer=observe, actor=actor,
                         **({"timing": w.policy.timing()} if actor is not None else {}))
    if not records or (actor is None and not result.success):
        return None
    # GRIPPER POSITION's next points: where the expert's labels lead, wherever someone else (a
    # policy, the noise) moved the arm; the executed path would show the push, not the fix.
    reasoning = labeler.label(records,
                              planned_path=actor is not None or result.perturbed_steps > 0)
    f224 = np.stack(frames224)
    return EpisodeData(
        task=job.task, instruction=task.instruction, seed=seed, images_jpeg=jpegs,
        images_224_jpeg=jpegs224, state=np.stack(states), action=np.stack(labels),
        action_executed=np.stack(executed), reasoning=reasoning, phase=phases,
        image_stats={IMAGE_224_KEY: _image_stats(f224)},
        policy_reasoning=actor.trace_column(len(labels)) if actor is not None else None,
        extra={"suite": job.suite, "noise": noisy, "turn": job.turn,
               **({"down_first": True} if job.down_first else {}),
               **({"hover_labels": True} if job.hover_labels else {}),
               **({"step_hand_labels": True} if job.step_hand_labels else {}),
               **({"grasp_xy_m": job.grasp_xy_m} if job.grasp_xy_m else {}),
               **({"noise_kind": job.noise_kind} if noisy else {}),
               "attempts": result.attempts,
               "perturbed_steps": result.perturbed_steps,
               **({"policy": w.policy.checkpoint, "policy_mode": w.policy.mode,
                   "policy_rotation": "held" if actor.hold else "policy",
                   **({"layout_memory_frames": w.policy.layout_memory_frames}
                      if w.policy.layout_memory_frames else {}),
                   **({"stage_confirm_steps": w.policy.stage_confirm_steps}
                      if w.policy.stage_confirm_steps > 1 else {}),
                   **({"hand_hold_steps": w.policy.hand_hold_steps,
                       "hands_held": actor.reasoner.hand_hold.held_steps}
                      if w.policy.hand_hold_steps > 1 else {}),
                   **({"heads_shift_px": w.policy.heads_shift_px}
                      if w.policy.heads_shift_px else {}),
                   **({"policy_latency_s": w.policy.latency_s,
                       "policy_settle_s": w.policy.settle_s}
                      if w.policy.latency_s or w.policy.settle_s else {}),
                   "policy_steps": actor.policy_steps, "expert_steps": actor.expert_steps,
                   "success": result.success}
                  if actor is not None else {})})


def _proprio(state) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw, gripper]: the TCP (extrinsic xyz Euler) and the hand's
    opening in [0, 1] (1 = open)."""
    x, y, z, w = state.ee_pose[3:]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([*state.ee_pose[:3], roll, pitch, yaw,
                     gripper_open01(state.gripper_width_m)], np.float32)


def record(suite_name: str, episodes: int, out: str, workers: int = 2, width: int = 640,
           height: int = 480, jpeg_quality: int = 90, noise_fraction: float = 0.3,
           seed0: int = RECORD_SEED0, name: str = "twin_demos", progress: bool = True,
           physics_hz: int = PHYSICS_HZ, policy=None, turn: bool = True,
           noise_kind: str = "bursts", down_first: bool = False,
           hover_labels: bool = False, step_hand_labels: bool = False,
           grasp_xy_m: float = 0.0) -> dict:
    """Records (or resumes recording) the dataset at `out`; returns the throughput report.
    `policy` (a `relabel.PolicySpec`): the episodes are that policy's rollouts, relabelled by the
    expert (DAgger), instead of the expert's demonstrations. `turn`, `down_first`: those of
    ExpertParams. `hover_labels`: MOVE REASONING's vertical side while approaching is the hover
    point's (`annotate.Labeler`'s `hover_m`). `step_hand_labels`: MOVE names the hand that each
    step's own action sets (`annotate.Labeler`'s `step_hand`). `grasp_xy_m`: the expert's
    (ExpertParams.grasp_xy_m).
    `noise_kind`: the noise of the `noise_fraction` episodes (`rollout.NOISE_KINDS`)."""
    from .rollout import NOISE_KINDS
    from .tasks import get_task
    if noise_kind not in NOISE_KINDS:
        raise ValueError(f"noise kind {noise_kind!r}: choose one of {sorted(NOISE_KINDS)}")
    from .expert import check_grasp_xy
    check_grasp_xy(grasp_xy_m)
    jobs = plan_jobs(suite_name, episodes, seed0, noise_fraction, turn, noise_kind, down_first,
                     hover_labels, step_hand_labels, grasp_xy_m)
    instructions = list(dict.fromkeys(get_task(j.task).instruction for j in jobs))
    writer = DatasetWriter(out, name, POLICY_HZ, width, height, instructions,
                           policy_reasoning=policy is not None)
    todo = jobs[writer.next_index:]
    bar = _progress(len(jobs), writer.next_index, progress)
    started, frames, skipped, cpu_s, solved = time.perf_counter(), 0, [], 0.0, []
    reached: list[set] = []  # each rollout's expert phases
    # each rollout's executed actions, expert labels and the steps the expert acted on
    moves: tuple[list, list, list] = ([], [], [])
    args = (width, height, jpeg_quality, physics_hz, policy)
    if workers > 1 and len(todo) > 1:
        ctx = mp.get_context("spawn")
        pool = ctx.Pool(workers, initializer=_init, initargs=args)
        results = pool.imap(record_job, todo)  # ordered: episodes land in index order
    else:
        pool = None
        _init(*args)
        results = map(record_job, todo)
    try:
        for job, ep, timing in results:
            cpu_s += timing["cpu_s"]
            if ep is None:
                skipped.append(f"{job.task}@{job.seed}")
                bar.update(1)
                continue
            writer.write(ep)
            frames += len(ep.action)
            solved.append(bool(ep.extra.get("success", True)))
            reached.append(set(ep.phase))
            if policy is not None:
                moves[0].append(ep.action_executed)
                moves[1].append(ep.action)
                moves[2].append(ep.extra["expert_steps"])
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    wall = time.perf_counter() - started
    done = len(todo) - len(skipped)
    per_demo = wall / max(1, done)
    return {"out": str(out), "episodes_written": done, "episodes_total": writer.next_index,
            "frames_written": frames, "skipped": skipped, "wall_s": round(wall, 1),
            "episodes_per_min": round(60 * done / max(wall, 1e-9), 2),
            "frames_per_s": round(frames / max(wall, 1e-9), 1),
            "projected_500_demos_min": round(500 * per_demo / 60, 1),
            # The workers' own CPU time: what 500 demos cost on `workers` free cores (the wall
            # figure above includes whatever else shares the CPU).
            "cpu_s_per_demo": round(cpu_s / max(1, done), 2),
            "projected_500_demos_free_cores_min": round(
                500 * cpu_s / max(1, done) / max(1, min(workers, len(todo))) / 60, 1),
            "bytes": sum(p.stat().st_size for p in writer.root.rglob("*") if p.is_file()),
            # A policy's rollouts: the share it solved (in process, synchronous at 5 Hz; the
            # expert acting on --expert-prob of the steps).
            # and how far it got: the share of rollouts in which the expert's phase (the state
            # the policy brought about) reached each phase at least once.
            **({"policy_success_rate": round(sum(solved) / max(1, len(solved)), 4),
                "policy_phases_reached": {
                    p: round(sum(p in r for r in reached) / max(1, len(reached)), 4) for p in PHASES},
                # and whether its moves go the expert's way on the states it reached (the
                # policy's own steps: those handed to the expert are not scored).
                "policy_agreement": agreement(*moves)}
               if policy is not None else {})}


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="demo", disable=not enabled, file=sys.stderr,
                desc="recording")


def policy_spec(args):
    """The `--policy` options as a `relabel.PolicySpec` (None without --policy); ValueError
    names the option to fix."""
    from agent.reasoner.schedulers import SCHEDULERS
    from .relabel import PolicySpec
    if not args.policy:
        return None
    if not (Path(args.policy) / "config.json").is_file():
        raise ValueError(f"--policy {args.policy}: not a checkpoint directory (no config.json)")
    if args.policy_mode not in SCHEDULERS:
        raise ValueError(f"--policy-mode {args.policy_mode!r}: choose one of {sorted(SCHEDULERS)}")
    return PolicySpec(args.policy, args.policy_mode, args.expert_prob, args.stage_s,
                      args.force_upto, args.policy_rotation, args.layout_memory,
                      args.stage_confirm_steps, args.hand_hold_steps,
                      args.policy_latency_s, args.policy_settle_s, args.heads_shift_px)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_twin.record")
    parser.add_argument("--suite", default="all")
    parser.add_argument("--episodes", type=int, default=125, help="per suite")
    parser.add_argument("--out", required=True)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--noise", type=float, default=0.3, help="fraction with noise injection")
    from agent.commands.twin_cmd import add_noise_kind_argument
    add_noise_kind_argument(parser)
    parser.add_argument("--seed", type=int, default=RECORD_SEED0)
    parser.add_argument("--physics-hz", type=int, default=PHYSICS_HZ)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    from agent.commands.twin_cmd import add_policy_arguments
    add_policy_arguments(parser)
    from agent.commands.twin_cmd import (DOWN_FIRST_HELP, GRASP_XY_HELP, HOVER_LABELS_HELP,
                                         NO_TURN_HELP, STEP_HAND_LABELS_HELP)
    parser.add_argument("--no-turn", action="store_true", help=NO_TURN_HELP)
    parser.add_argument("--down-first", action="store_true", help=DOWN_FIRST_HELP)
    parser.add_argument("--hover-labels", action="store_true", help=HOVER_LABELS_HELP)
    parser.add_argument("--step-hand-labels", action="store_true", help=STEP_HAND_LABELS_HELP)
    parser.add_argument("--grasp-xy-m", type=float, default=0.0, metavar="M", help=GRASP_XY_HELP)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        policy = policy_spec(args)
    except ValueError as e:
        parser.error(str(e))
    from .serve import choose_gl
    choose_gl()
    try:
        report = record(args.suite, args.episodes, args.out, args.workers, args.width,
                        args.height, noise_fraction=args.noise, seed0=args.seed,
                        progress=not args.no_progress, physics_hz=args.physics_hz,
                        policy=policy, turn=not args.no_turn, noise_kind=args.noise_kind,
                        down_first=args.down_first, hover_labels=args.hover_labels,
                        step_hand_labels=args.step_hand_labels, grasp_xy_m=args.grasp_xy_m)
    except ValueError as e:
        parser.error(str(e))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
