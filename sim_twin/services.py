"""The twin's own keys on the agent bus: the privileged `TwinState` (~20 Hz), the reset
queryable and the camera's `CameraInfo` (~1 Hz)."""

from __future__ import annotations

import json
import logging
import threading
import time

from agent.bus.keys import Keys
from agent.bus.messages import TwinState
from agent.bus.session import Bus
from agent.config import CameraConfig

from .camera import camera_info
from .node import deferred_reply
from .gripper import EPSILON_M
from .layout import stage_done
from .machine import ArmMachine
from .objects import BOWL_RADIUS_M, BOWL_WALL_HEIGHT_M, CUBE_HALF_M, PLATE_HALF_HEIGHT_M, spec
from .sim import TwinSim
from .tasks import TASKS, get_task

log = logging.getLogger("sim_twin.serve")

TWIN_STATE_HZ = 50.0  # fine enough to time a stop to the 20 ms
INFO_PERIOD_S = 1.0


def twin_state(sim: TwinSim, extra: dict | None = None) -> TwinState:
    """The privileged state: what the scripted expert and the supervisor may read."""
    r = sim.reading()
    task, episode = sim.task, sim.episode
    first = episode.stages[0]
    bodies = sorted({b for s in episode.stages for b in (s.object, s.place) if b})
    with sim.lock:  # one physics instant for the poses, the hand and the goals
        objects = sim.object_poses()
        held = {b: sim.held(b) for b in bodies}
        stages_done = [stage_done(s, objects, sim.object_speed, sim.held) for s in episode.stages]
    info = {"instruction": task.instruction, "seed": sim.seed, "object": first.object,
            "place": first.place, "cube_half_m": CUBE_HALF_M, "bowl_radius_m": BOWL_RADIUS_M,
            "bowl_wall_height_m": BOWL_WALL_HEIGHT_M, "plate_half_height_m": PLATE_HALF_HEIGHT_M,
            "gripper_grasped": r.gripper.grasped, "gripper_moving": r.gripper.moving,
            "grasp_epsilon_m": EPSILON_M,
            "stages": [[s.object, s.goal, s.place] for s in episode.stages],
            "half_height_m": {b: spec(b).half_height_m for b in bodies},
            "grasp_period_rad": {b: spec(b).grasp_period_rad for b in bodies},
            "names": dict(episode.names),
            # What the policy's own states need for relabelling (`Expert.sync`): which bodies
            # are in the hand, and which stages' goals hold now.
            "held": held,
            "stages_done": stages_done}
    info.update(extra or {})
    return TwinState(
        t_sim_s=r.time_s, t_mono_ns=time.monotonic_ns(), episode_id=sim.episode_id,
        task=task.name, ee_pose=tuple(float(v) for v in r.pose),
        gripper_width_m=float(r.gripper.width_m),
        objects={k: [float(v) for v in p] for k, p in objects.items()},
        success=all(stages_done), info=info)  # what `sim.success()` computes


def parse_reset(payload: bytes, current_task: str) -> tuple[str, int, str]:
    """(task, seed, episode_id) of a reset request, or `ValueError` with the reason."""
    try:
        body = json.loads(payload or b"{}")
    except ValueError as e:
        raise ValueError(f"not JSON: {e}") from None
    if not isinstance(body, dict):
        raise ValueError("expected a JSON object")
    unknown = sorted(set(body) - {"episode_id", "seed", "task"})
    if unknown:
        raise ValueError(f"unknown fields {unknown}; expected episode_id, seed, task")
    seed, episode, task = body.get("seed"), body.get("episode_id", ""), body.get("task")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError("seed must be an integer")
    if not isinstance(episode, str):
        raise ValueError("episode_id must be a string")
    task = current_task if task in (None, "") else task
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(sorted(TASKS))}")
    return task, seed, episode


class ResetHandler:
    """`keys.twin_reset`: re-lays the scene for the seed and homes the arm, serialised with the
    node's targets through the arm thread."""

    def __init__(self, sim: TwinSim, machine: ArmMachine):
        self.sim, self.machine = sim, machine

    def __call__(self, query) -> None:
        payload, reply = deferred_reply(query)

        try:
            task, seed, episode = parse_reset(payload, self.sim.task.name)
        except ValueError as e:
            return reply(json.dumps({"ok": False, "error": str(e)}).encode())

        def do_reset() -> bytes:
            t = get_task(task)
            self.sim.reset(t, seed, episode)
            log.info("reset: task %s, seed %d, episode %r", task, seed, episode)
            return json.dumps({"ok": True, "task": t.name, "instruction": t.instruction}).encode()

        self.machine.post("reset", do_reset, reply)
        return None


def publish_loop(stopping: threading.Event, period_s: float, publish) -> None:
    """Calls `publish()` at once and then every `period_s`, until `stopping`; a failure is
    logged, never fatal."""
    while True:
        try:
            publish()
        except Exception:  # one bad sample must not end the twin's publishing
            log.exception("publishing failed")
        if stopping.wait(period_s):
            return


def info_publisher(bus: Bus, keys: Keys, cfg: CameraConfig):
    return lambda: bus.publish(keys.camera("info"), camera_info(cfg))


def state_publisher(bus: Bus, keys: Keys, sim: TwinSim, stats):
    return lambda: bus.publish(keys.twin_state, twin_state(sim, stats()), drop=True)
