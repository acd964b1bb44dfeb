"""Policy rollouts relabelled by the expert (DAgger): the recorder's actor when it records with
`--policy CKPT`.

At each policy step the twin policy (the reasoner, in process, on the frame the recorder has just
rendered) chooses the executed action, except with probability `expert_prob`, when the expert's
own label is executed (DAgger's beta: it keeps an episode from sitting in one wrong state for its
whole length). The label written is always the expert's, for the state the policy reached, so the
dataset shows the corrections from the states the policy itself gets into: the states plain
demonstrations never visit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PolicySpec:
    checkpoint: str
    mode: str = "fast"        # a scheduler of agent.reasoner.schedulers
    expert_prob: float = 0.3  # DAgger's beta, per step
    # The rollout's length per stage, simulated seconds: the demonstrations take 13-14 s (65-70
    # steps) a stage; a policy not done by 30 s is stuck, and its labels only repeat.
    stage_s: float = 30.0
    # A diagnostic, not DAgger: the reasoning up to and including this tag is the expert's
    # own (written from the privileged state, as the labels are), the model writes the rest
    # and the action, greedily ("": the model writes everything, through `mode`).
    force_upto: str = ""
    # The executed rotation, as the agent's `policy.rotation` (agent/reasoner/orientation.py):
    # `auto` holds the hand's orientation for a position-only checkpoint, as deployed.
    rotation: str = "auto"
    # The agent's `policy.layout_memory_frames` (agent/reasoner/layoutmemory.py; 0: off).
    layout_memory_frames: int = 0
    # The agent's `policy.stage_confirm_steps` (agent/reasoner/stagehold.py; 1: no hold).
    stage_confirm_steps: int = 1
    # The agent's `policy.hand_hold_steps` (agent/reasoner/handhold.py; 0 or 1: off).
    hand_hold_steps: int = 0
    # The agent's schedule replayed in simulated time (rollout.AgentTiming): the action applied
    # this long after its frame, and the next frame this long after that (0, 0: lockstep).
    latency_s: float = 0.0
    settle_s: float = 0.0
    # The agent's `policy.heads_shift_px` (agent/reasoner/layoutshift.py; 0: off).
    heads_shift_px: int = 0

    def __post_init__(self):
        if not 0.0 <= self.expert_prob <= 1.0:
            raise ValueError(f"--expert-prob {self.expert_prob}: must be within 0..1")
        if self.stage_s <= 0:
            raise ValueError(f"--stage-s {self.stage_s}: must be positive")
        from agent.reasoner.orientation import ROTATION_MODES
        if self.rotation not in ROTATION_MODES:
            raise ValueError(f"--policy-rotation {self.rotation!r}: one of "
                             f"{', '.join(ROTATION_MODES)}")
        from agent.reasoner.layoutmemory import MAX_MEMORY_FRAMES
        if not 0 <= self.layout_memory_frames <= MAX_MEMORY_FRAMES:
            raise ValueError(f"--layout-memory {self.layout_memory_frames}: must be within "
                             f"0..{MAX_MEMORY_FRAMES} frames (0: off)")
        from agent.reasoner.stagehold import MAX_CONFIRM_STEPS
        if not 1 <= self.stage_confirm_steps <= MAX_CONFIRM_STEPS:
            raise ValueError(f"--stage-confirm-steps {self.stage_confirm_steps}: must be "
                             f"within 1..{MAX_CONFIRM_STEPS} frames (1: no hold)")
        from agent.reasoner.handhold import MAX_HOLD_STEPS
        if not 0 <= self.hand_hold_steps <= MAX_HOLD_STEPS:
            raise ValueError(f"--hand-hold-steps {self.hand_hold_steps}: must be within "
                             f"0..{MAX_HOLD_STEPS} steps (0 or 1: off)")
        self.timing()  # its range checks
        from agent.reasoner.layoutshift import MAX_SHIFT_PX
        if not 0 <= self.heads_shift_px <= MAX_SHIFT_PX:
            raise ValueError(f"--heads-shift-px {self.heads_shift_px}: must be within "
                             f"0..{MAX_SHIFT_PX} px (0: off)")
        from agent.reasoner.ecot import TAGS
        if self.force_upto and self.force_upto not in TAGS[:-1]:
            raise ValueError(f"--force-upto {self.force_upto!r}: a reasoning tag, one of "
                             f"{', '.join(TAGS[:-1])}")

    def timing(self):
        """The rollout's schedule (`rollout.AgentTiming`, which checks the ranges)."""
        from .rollout import AgentTiming
        return AgentTiming(self.latency_s, self.settle_s)


def load_reasoner(spec: PolicySpec):
    """The reasoner on the transformers engine. Load it before the renderer's GL context exists:
    torch's import of triton crashes once an EGL context is up."""
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    return build_reasoner(ReasonerSpec(model=spec.checkpoint, engine="transformers",
                                       mode=spec.mode,
                                       layout_memory_frames=spec.layout_memory_frames,
                                       stage_confirm_steps=spec.stage_confirm_steps,
                                       hand_hold_steps=spec.hand_hold_steps,
                                       heads_shift_px=spec.heads_shift_px))


class PolicyActor:
    """`actor(step, state, label)` for `rollout.run_episode`: one episode's policy actions.
    `frame()` renders the step's 224x224 policy image (the recorder's own `observe` reuses it)."""

    def __init__(self, reasoner, spec: PolicySpec, instruction: str, seed: int, frame,
                 oracle=None):
        """`oracle(step, state, label)`: the expert's trace text for this step (needed with
        `spec.force_upto`)."""
        if spec.force_upto and oracle is None:
            raise ValueError("force_upto needs the oracle's trace")
        self.reasoner, self.spec, self.instruction, self.frame = reasoner, spec, instruction, frame
        self.oracle = oracle
        from agent.reasoner.orientation import holds
        self.hold = holds(spec.rotation, reasoner.position_only)
        self.rng = np.random.default_rng(seed + 15485863)
        self.policy_steps = 0
        self.expert_steps: list[int] = []  # the steps handed to the expert (--expert-prob)
        # step -> the policy's own trace text, the reasoning its action was conditioned on
        # (not kept for the expert's steps or under force_upto, where part of it is given)
        self.traces: dict[int, str] = {}
        reasoner.reset()

    def __call__(self, step: int, state, label) -> np.ndarray:
        image = self.frame(step)  # rendered whoever acts: the recorder writes every frame
        if self.rng.random() < self.spec.expert_prob:
            self.expert_steps.append(step)
            return label
        if self.spec.force_upto:
            delta = decide_forced(self.reasoner, image, self.instruction, step,
                                  self.oracle(step, state, label), self.spec.force_upto,
                                  self._proprio(state))
        else:
            delta, decision = self.reasoner.decide(image, self.instruction, step,
                                                   self._proprio(state))
            self.traces[step] = self.reasoner.policy_text(decision)
        self.policy_steps += 1
        if self.hold:  # as the reasoning worker does, from the measured orientation
            from agent.reasoner.orientation import held
            delta = held(delta, state.ee_pose[3:7])
        return np.asarray(delta, float)

    def trace_column(self, n_steps: int) -> list[str]:
        """The policy's trace of each of the episode's steps ("" where it wrote none)."""
        return [self.traces.get(step, "") for step in range(n_steps)]

    def _proprio(self, state):
        """The arm's measured state, for a policy that takes it (None otherwise)."""
        if not self.reasoner.proprio_dims:
            return None
        from agent.reasoner.proprio import proprio_from
        return proprio_from(state.ee_pose[:3], state.gripper_width_m)


def decide_forced(reasoner, rgb224, instruction: str, step: int, trace_text: str,
                  upto: str, proprio=None) -> tuple[float, ...]:
    """The action after `trace_text`'s steps up to and including `upto` (its text tokenised as
    the training data is: `" " + text`), the model writing the later steps and the action
    greedily, one step after the other as `ecot` does."""
    from agent.reasoner import ecot
    from agent.reasoner.runtime import to_delta
    from agent.reasoner.schedulers import Observation
    from agent.reasoner.schedulers.base import Ctx
    from agent.reasoner.schedulers.sequential import run_action, run_steps
    sched, policy = reasoner.scheduler, reasoner.policy
    ctx = Ctx(sched, Observation(rgb224, instruction, step, proprio))
    given = ecot.parse_trace(trace_text)
    order = list(sched.order)
    keep = {tag: policy.tokenizer.encode(" " + given.get(tag), add_special_tokens=False)
            if given.get(tag) else [] for tag in order[:order.index(upto) + 1]}
    steps = run_steps(ctx, order, [], [], keep)
    return to_delta(policy, run_action(ctx, steps, []))
