"""Closed-loop rollouts in one process, no bus: the expert's actions applied as the executor
applies them ("goal = measured TCP + delta", streamed through franka_node's own pacing at 50 Hz
under the node's guard). For tests and, later, demonstrations."""

from __future__ import annotations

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


@dataclass
class Rollout:
    success: bool
    policy_steps: int
    sim_time_s: float
    refused: int
    attempts: int


def run_episode(sim: TwinSim, expert: Expert, max_sim_s: float = 40.0,
                params: StreamParams = StreamParams()) -> Rollout:
    """Runs one episode from the sim's current layout until success or `max_sim_s`."""
    expert.reset()
    start = sim.start_cartesian()
    guard = Guard(GuardOptions(), KIND_CARTESIAN, start)
    guard.set_holder(1, 0)
    current, goal = start.copy(), start.copy()
    steps_per_tick = round(1.0 / (params.stream_hz * sim.dt_s))
    ticks_per_action = round(params.stream_hz / params.policy_hz)
    gripper_open, seq, refused, t0 = None, 0, 0, sim.data.time
    for tick in range(int(max_sim_s * params.stream_hz)):
        measured = sim.reading().pose
        if tick % ticks_per_action == 0:
            state = twin_state(sim)
            if state.success:
                return Rollout(True, tick // ticks_per_action, sim.data.time - t0, refused,
                               expert.attempts)
            action = expert.act(state)
            goal = np.r_[measured[:3] + action[:3], compose_rotvec(measured[3:], action[3:6])]
            gripper_open = _gripper(sim, action[6] > 0.5, gripper_open, params)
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
    return Rollout(False, int(max_sim_s * params.policy_hz), sim.data.time - t0, refused,
                   expert.attempts)


def _gripper(sim: TwinSim, want_open: bool, is_open, params: StreamParams):
    """As the executor does it: a move to the open width, or a grasp at 0 with the force."""
    if want_open != is_open:
        if want_open:
            sim.gripper_width(params.open_width_m)
        else:
            sim.gripper_grasp(0.0, params.grasp_force_n)
    return want_open
