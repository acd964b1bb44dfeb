"""`Reasoner`: policy + engine + scheduler wired together; frames in, 7-DoF deltas out.

Built in one place (`build_reasoner`) from the run config, so the worker, the benchmark and the
tests share the object graph: load the policy, build the engine, then the mode's scheduler.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .actions import gripper_to_open01
from .budget import Budget
from .handhold import HandHold
from .layoutmemory import LayoutMemory
from .stagehold import StageHold

log = logging.getLogger("ecot.reasoner")


@dataclass(frozen=True)
class ReasonerSpec:
    model: str                  # checkpoint dir, `twin` or `tiny`
    engine: str = "transformers"
    mode: str = "fast-async"
    device: str = "cpu"
    unnorm_key: str = ""
    cache_dir: str = ""         # where `tiny` is generated ("" = ~/.cache/ecot-agent)
    force_budget: bool | None = None  # None: forced ECoT step lengths iff random weights
    layout_heads: bool = True   # a checkpoint's layout heads write VISIBLE OBJECTS (models/heads.py)
    stage_confirm_steps: int = 1  # frames the stage head's new step must hold (stagehold.py)
    layout_memory_frames: int = 0  # the layout heads' objects kept across frames (layoutmemory.py)
    hand_hold_steps: int = 0    # steps a changed hand is kept (handhold.py; 0 or 1: off)
    heads_shift_px: int = 0     # the layout heads read over shifted copies too (layoutshift.py)

    @property
    def dtype(self) -> str:
        return "bfloat16" if self.device == "cuda" else "float32"


class Reasoner:
    def __init__(self, policy, engine, scheduler, hand_hold: HandHold | None = None):
        self.policy, self.engine, self.scheduler = policy, engine, scheduler
        self.hand_hold = hand_hold or HandHold()  # off unless built with hand_hold_steps

    @property
    def proprio_dims(self) -> int:
        """How many values of the arm's state the policy takes with each image (0: none)."""
        return self.policy.proprio_dims

    @property
    def position_only(self) -> bool:
        """Whether the policy's rotation outputs are untrained (agent/reasoner/orientation.py)."""
        return bool(getattr(self.policy, "position_only", False))

    def decide(self, rgb224: np.ndarray, instruction: str, t: int, proprio=None):
        """(delta7, decision): the un-normalised EE delta and what produced it. `proprio`: the
        arm's state, for a policy that takes it (`proprio_dims`; twin.PROPRIO_NAMES)."""
        from .schedulers import Observation
        d = self.scheduler.step(Observation(rgb224, instruction, t,
                                            None if proprio is None else tuple(proprio)))
        return self.hand_hold.apply(to_delta(self.policy, d.action_ids)), d

    def step_text(self, decision, tag: str) -> str | None:
        """The text of `tag`'s step in the trace the decision's action was conditioned on."""
        ids = dict(decision.steps).get(tag)
        return None if ids is None else self.policy.decode(ids).strip()

    def policy_text(self, decision) -> str:
        """The trace text of a decision (the reasoning the action was conditioned on)."""
        from .schedulers.base import steps_text
        return steps_text(self.policy, decision.steps) + " ACTION:"

    def reset(self) -> None:
        self.scheduler.reset()
        self.hand_hold.reset()
        self.engine.reset_prefix_cache()

    def close(self) -> None:
        self.scheduler.close()
        self.engine.close()


def to_delta(policy, action_ids: list[int]) -> tuple[float, ...]:
    """7 action ids -> (dx, dy, dz m, droll, dpitch, dyaw rad, gripper [0, 1], 1 = open)."""
    a = policy.actions.decode(action_ids)
    if policy.stats is not None:
        a = policy.stats.unnormalize(a)
    a = np.asarray(a, dtype=float)
    return tuple(float(x) for x in a[:6]) + (gripper_to_open01(a[6]),)


def build_reasoner(spec: ReasonerSpec, policy=None, engine=None) -> Reasoner:
    from .checkpoints import resolve_model
    from .engines import make_engine
    from .models.load import load_policy
    from .schedulers import SCHEDULERS, make_scheduler
    if spec.mode not in SCHEDULERS:
        raise ValueError(f"policy.mode {spec.mode!r}: choose one of {sorted(SCHEDULERS)}")
    if policy is None:
        path = resolve_model(spec.model, spec.cache_dir or None)
        quantize = SCHEDULERS[spec.mode].quantize
        if quantize and spec.device == "cuda":
            quantize = "bnb8"
        policy = load_policy(path, spec.dtype, spec.device, spec.unnorm_key, quantize,
                             layout_heads=spec.layout_heads, heads_shift_px=spec.heads_shift_px)
    engine = engine or make_engine(spec.engine, policy)
    force = policy.random_init if spec.force_budget is None else spec.force_budget
    if force:
        log.info("%s has random weights: forcing ECoT step lengths", policy.name)
    scheduler = make_scheduler(spec.mode, engine, Budget() if force else None)
    scheduler.stage_hold = StageHold(spec.stage_confirm_steps)
    scheduler.layout_memory = LayoutMemory(spec.layout_memory_frames)
    return Reasoner(policy, engine, scheduler, HandHold(spec.hand_hold_steps))


def spec_from_config(cfg) -> ReasonerSpec:
    p = cfg.policy
    return ReasonerSpec(model=p.model, engine=p.engine, mode=p.mode, device=p.device,
                        unnorm_key=p.unnorm_key, layout_heads=p.layout_heads,
                        stage_confirm_steps=p.stage_confirm_steps,
                        layout_memory_frames=p.layout_memory_frames,
                        hand_hold_steps=p.hand_hold_steps, heads_shift_px=p.heads_shift_px,
                        cache_dir=str(Path(cfg.logger.dir) / "cache"))
