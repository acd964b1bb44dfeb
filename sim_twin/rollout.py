"""Closed-loop rollouts in one process, no bus: the expert's actions applied as the executor
applies them ("goal = measured TCP + delta", streamed through franka_node's own pacing at 50 Hz
under the node's guard), as fast as the CPU goes. For the expert's evaluation and the
demonstration recorder.

Noise injection (DART-style "perturb and recover"): with `NoiseParams`, short bursts of a random
translation are added to the *executed* action in the free-space phases; the expert, closed-loop,
recovers. The *label* stays the expert's clean action, so demonstrations cover off-nominal states
with corrective labels.

Drift (`DriftParams`, session 10): longer runs of a steady offset (several steps of a few mm
each, up to 12 cm in all) in every moving phase, the descent and the carry included, with the
expert's phase read from the state (`Expert.sync`) as in a relabelled policy rollout. It puts
the arm where a learned policy's own errors take it (low beside the object, the load off its
line) with the expert's corrections as the labels, at the recorder's cost rather than a policy
rollout's.

Start pushes (`StartParams`, session 15): every approach starts from the same ready pose, so a
policy's first, wrong-sided moves take it where no demonstration went. A start-pushed episode
begins with one drift from the first step (a steady 1-2 cm a step, mostly sideways, for 3-8
steps), and the expert's labels bring it back: the approach then starts from many places.

The agent's timing (`AgentTiming`, session 46): through the agent a CPU policy acts on a frame
a whole inference after it was captured, and its next frame is captured as the action is
published; here each step acts on the frame of its own tick. `AgentTiming(latency_s, settle_s)`
replays the agent's schedule in simulated time: the action is applied `latency_s` after its
frame (the arm going on towards the previous goal meanwhile, as the executor holds it), and
the next frame is taken `settle_s` after that (the worker's `policy.settle_s`), or a policy
period after the last, whichever is later. A diagnostic of the policy under its deployed
latency, deterministic where the agent's real-time runs are not."""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np
from franka_node._targets import cartesian_step

from safety.rotation import compose_rotvec

from .expert import Expert
from .guard import Guard, GuardOptions
from .services import twin_state
from .sim import TwinSim
from .wire import KIND_CARTESIAN, TARGET_ANCHOR, TargetMsg


@dataclass(frozen=True)
class StreamParams:
    policy_hz: float = 5.0
    stream_hz: float = 50.0
    max_velocity_mps: float = 0.25
    max_angular_velocity_radps: float = 0.8
    lead_m: float = 0.03
    angular_lead_rad: float = 0.15
    open_width_m: float = 0.08
    grasp_force_n: float = 20.0


@dataclass(frozen=True)
class NoiseParams:
    start_probability: float = 0.06  # per policy step, outside a burst
    burst_steps: tuple[int, int] = (2, 4)  # inclusive
    magnitude_m: float = 0.015  # per policy step, added to the executed translation
    phases: tuple[str, ...] = ("approach", "carry", "retreat")
    seed_offset: int = 7919  # the burst generator's seed is the episode's seed + this
    sync: bool = False  # the bursts stay in free space: the expert's own machine keeps up
    at_start: bool = False  # a burst begins at the first step, whatever `start_probability`
    vertical_scale: float = 1.0  # the push direction's z, scaled (before it is normalised)


@dataclass(frozen=True)
class DriftParams:
    start_probability: float = 0.08  # per policy step, outside a drift
    burst_steps: tuple[int, int] = (3, 10)  # inclusive: a drift's length
    magnitude_m: tuple[float, float] = (0.004, 0.012)  # per policy step, uniform
    phases: tuple[str, ...] = ("approach", "descend", "lift", "carry", "lower", "retreat")
    seed_offset: int = 104729
    sync: bool = True  # a drift in the descent or the carry can outrun the phase machine
    at_start: bool = False
    vertical_scale: float = 1.0


@dataclass(frozen=True)
class StartParams(DriftParams):
    """One push off the ready pose at the first step, then the expert's recovery."""
    start_probability: float = 0.0  # no drifts after the first
    burst_steps: tuple[int, int] = (3, 8)
    magnitude_m: tuple[float, float] = (0.01, 0.02)
    phases: tuple[str, ...] = ("approach",)
    seed_offset: int = 130363
    at_start: bool = True
    vertical_scale: float = 0.3  # mostly sideways: the side of the target is what it teaches


@dataclass(frozen=True)
class DescentParams(DriftParams):
    """Sideways pushes in the descent, the expert correcting on the way down. The
    demonstrations descend only once over the object (below 10 cm a label names a depth or
    sideways side on ~6 % of drift-a's approach and descent steps), so a policy learns "low
    means over it"; in closed loop it gets low ~6 cm off and never corrects (docs/training.md,
    session 17)."""
    start_probability: float = 0.5  # per descent step outside a push
    burst_steps: tuple[int, int] = (2, 4)
    magnitude_m: tuple[float, float] = (0.01, 0.02)
    phases: tuple[str, ...] = ("descend",)
    seed_offset: int = 155921
    vertical_scale: float = 0.0  # sideways only: the descent itself goes on


@dataclass(frozen=True)
class WideDescentParams(DescentParams):
    """Descent pushes two to three times as large. `DescentParams` leaves the hand a median
    3-7 px (in the 224 px image) off the object below 10 cm, where a policy's closed loop gets
    there ~14 px off (docs/training.md, session 18): its low, well-off states were not in the
    demonstrations."""
    magnitude_m: tuple[float, float] = (0.025, 0.04)
    seed_offset: int = 160001


NOISE_KINDS = {"bursts": NoiseParams, "drift": DriftParams, "start": StartParams,
               "descent": DescentParams, "descent-wide": WideDescentParams}


class Perturber:
    """The noise bursts (or drifts) of one episode, seeded."""

    def __init__(self, params: NoiseParams | DriftParams, seed: int):
        self.params, self.rng = params, np.random.default_rng(seed + params.seed_offset)
        self.left, self.offset, self.first = 0, np.zeros(3), True

    def __call__(self, phase: str, action: np.ndarray) -> np.ndarray:
        p = self.params
        forced = self.first and p.at_start
        self.first = False
        if (self.left == 0 and phase in p.phases
                and (forced or self.rng.random() < p.start_probability)):
            self.left = int(self.rng.integers(p.burst_steps[0], p.burst_steps[1] + 1))
            d = self.rng.normal(size=3) * (1.0, 1.0, p.vertical_scale)
            size = (self.rng.uniform(*p.magnitude_m) if isinstance(p.magnitude_m, tuple)
                    else p.magnitude_m)
            self.offset = d / max(np.linalg.norm(d), 1e-9) * size
        if self.left == 0 or phase not in p.phases:
            self.left = 0
            return action
        self.left -= 1
        return np.r_[action[:3] + self.offset, action[3:]]


@dataclass(frozen=True)
class AgentTiming:
    """The agent's schedule, in simulated seconds (module docstring); 0 and 0: each action is
    applied on its frame's tick, the recorder's own timing."""
    latency_s: float = 0.0   # frame capture to the action's application (the inference)
    settle_s: float = 0.0    # the action's application to the next frame (policy.settle_s)

    def __post_init__(self):
        if not 0.0 <= self.latency_s <= MAX_LATENCY_S:
            raise ValueError(f"--policy-latency-s {self.latency_s}: must be within "
                             f"0..{MAX_LATENCY_S} s")
        if not 0.0 <= self.settle_s <= MAX_SETTLE_S:
            raise ValueError(f"--policy-settle-s {self.settle_s}: must be within "
                             f"0..{MAX_SETTLE_S} s (the agent's policy.settle_s range)")

    def ticks(self, stream_hz: float, ticks_per_action: int) -> tuple[int, int]:
        """(frame to application, frame to the next frame), in stream ticks."""
        latency = round(self.latency_s * stream_hz)
        return latency, max(ticks_per_action, latency + round(self.settle_s * stream_hz))


# The agent's executor drops an action older than its TTL (at most safety's 2 s stop), and
# its policy.settle_s is at most 1 s (agent/config.py).
MAX_LATENCY_S, MAX_SETTLE_S = 2.0, 1.0


@dataclass
class Rollout:
    success: bool
    policy_steps: int
    sim_time_s: float
    refused: int
    attempts: int
    perturbed_steps: int = 0


def run_episode(sim: TwinSim, expert: Expert, max_sim_s: float = 40.0,
                params: StreamParams = StreamParams(),
                noise: NoiseParams | DriftParams | None = None,
                observer=None, actor=None, sync: bool = False,
                timing: AgentTiming = AgentTiming()) -> Rollout:
    """Runs one episode from the sim's current layout until success or its policy steps
    (`max_sim_s` at `params.policy_hz`) are spent.

    `observer(step, state, label, executed)` is called at every policy step, before the action
    is applied (the recorder renders the frame there); not at the final, successful state.
    `actor(step, state, label)`: the action to execute instead of the expert's label (a policy
    being relabelled by the expert, DAgger-style); the label is still the expert's, its phase
    read from the state each step (`Expert.sync`; `sync=True` does that without an actor).
    `timing`: when each action is applied and the next frame taken (`AgentTiming`)."""
    expert.reset()
    perturb = Perturber(noise, sim.seed) if noise is not None else None
    sync = sync or (noise is not None and noise.sync)
    perturbed = 0
    start = sim.start_cartesian()
    guard = Guard(GuardOptions(), KIND_CARTESIAN, start)
    guard.set_holder(1, 0)
    current, goal = start.copy(), start.copy()
    steps_per_tick = round(1.0 / (params.stream_hz * sim.dt_s))
    ticks_per_action = round(params.stream_hz / params.policy_hz)
    latency_ticks, frame_ticks = timing.ticks(params.stream_hz, ticks_per_action)
    max_steps = int(max_sim_s * params.policy_hz)
    gripper_open, seq, refused, t0 = None, 0, 0, sim.data.time
    step, tick, next_frame = 0, 0, 0
    pending = collections.deque()  # (tick to apply it, action): at most the last two frames'
    while True:
        measured = sim.reading().pose
        if tick == next_frame:
            if step == max_steps:
                break
            state = twin_state(sim)
            if state.success:
                return Rollout(True, step, sim.data.time - t0, refused, expert.attempts,
                               perturbed)
            if actor is not None or sync:
                expert.sync(state)  # someone else drives: the machine's phase may be stale
            label = expert.act(state)
            if actor is not None:
                action = actor(step, state, label)  # `label` if the expert acts
            else:
                action = perturb(expert.phase, label) if perturb is not None else label
            perturbed += int(action is not label)
            if observer is not None:
                observer(step, state, label, action)
            pending.append((tick + latency_ticks, action))
            next_frame, step = tick + frame_ticks, step + 1
        while pending and pending[0][0] == tick:  # latency_s 0: on its own frame's tick
            goal, gripper_open = _apply(sim, pending.popleft()[1], measured, gripper_open, params)
        current = cartesian_step(current, goal, measured, params.max_velocity_mps,
                                 params.max_angular_velocity_radps, params.lead_m,
                                 params.angular_lead_rad, params.stream_hz)
        seq += 1
        msg = TargetMsg(KIND_CARTESIAN, TARGET_ANCHOR, 1, seq, 0, tuple(current))
        if guard.check(msg, int(sim.data.time * 1e9), measured) is None:
            sim.set_target(current)
        else:
            refused += 1
        sim.step(steps_per_tick)
        tick += 1
    return Rollout(False, max_steps, sim.data.time - t0, refused, expert.attempts, perturbed)


def _apply(sim: TwinSim, action, measured, gripper_open, params: StreamParams):
    """The goal for `action` from the TCP measured now (as the executor applies it), and the
    hand commanded."""
    goal = np.r_[measured[:3] + action[:3], compose_rotvec(measured[3:], action[3:6])]
    return goal, _gripper(sim, action[6] > 0.5, gripper_open, params)


def _gripper(sim: TwinSim, want_open: bool, is_open, params: StreamParams):
    """As the executor does it: a move to the open width, or a grasp at 0 with the force."""
    if want_open != is_open:
        if want_open:
            sim.gripper_width(params.open_width_m)
        else:
            sim.gripper_grasp(0.0, params.grasp_force_n)
    return want_open
