"""The run config: one YAML file, parsed into frozen, typed dataclasses.

`load_config(path)` returns an `AgentConfig` or raises `ConfigError` naming the key and the fix.
Every section and field is documented beside it; `configs/sim.yaml` and `configs/real.yaml`
are the two examples.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from safety import SafetyLimits

from .configload import ConfigError, as_dict, load_dataclass, read_yaml, require

__all__ = ["AgentConfig", "ConfigError", "load_config", "as_dict", "replace"]

_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def _endpoint(value: str, where: str) -> None:
    require(bool(re.match(r"^(tcp|udp|tls|quic|unixsock-stream)/.+", value)), where,
            f"{value!r} is not a Zenoh endpoint; write it like tcp/127.0.0.1:7447")


@dataclass(frozen=True)
class BusConfig:
    # Zenoh mode of every worker's session. Peer mode on loopback is the single-host default;
    # `client` connects to a router (see configs/zenoh/ for the multi-host layout).
    mode: Literal["peer", "client"] = "peer"
    # Where the supervisor's bus anchor listens; workers connect here and find each other.
    anchor: str = "tcp/127.0.0.1:7448"
    # Extra endpoints every worker connects to (a router on another host, say).
    connect: tuple[str, ...] = ()
    # Zenoh link lease: a killed worker's liveliness token disappears at once (the link
    # closes), a frozen one's after this. 500 ms keeps a frozen worker's detection under 1 s.
    lease_ms: int = 500
    # A Zenoh JSON5 config file merged under these settings (TLS, access control).
    zenoh_config: str = ""

    def __post_init__(self):
        _endpoint(self.anchor, "bus.anchor")
        for i, ep in enumerate(self.connect):
            _endpoint(ep, f"bus.connect[{i}]")
        require(100 <= self.lease_ms <= 10_000, "bus.lease_ms", "must be within 100..10000 ms")


@dataclass(frozen=True)
class ArmConfig:
    # The franka-node endpoint (the real node on the RT PC, or the twin).
    endpoint: str = "tcp/127.0.0.1:7447"
    # The `[[arm]]` name: keys are franka/<name>/*.
    name: str = "panda"
    # Seconds to wait for the node's first state before giving up.
    connect_timeout_s: float = 5.0

    def __post_init__(self):
        _endpoint(self.endpoint, "arm.endpoint")
        require(bool(_NAME.match(self.name)) and self.name not in ("node", "cam"), "arm.name",
                f"{self.name!r} must match [A-Za-z0-9_-]+ and be neither 'node' nor 'cam'")
        require(self.connect_timeout_s > 0, "arm.connect_timeout_s", "must be positive")


@dataclass(frozen=True)
class CameraConfig:
    # `twin`: rendered by the MuJoCo twin; `realsense`: a D455 through pyrealsense2.
    driver: Literal["twin", "realsense"] = "twin"
    # Topic name: ecot/<robot>/camera/<name>/{color,depth,info}.
    name: str = "front"
    width: int = 640
    height: int = 480
    fps: int = 15
    # Also publish depth (z16, mm).
    depth: bool = True
    # Color encoding on the bus: JPEG keeps frames small for the logger and remote hosts.
    encoding: Literal["jpeg", "rgb8"] = "jpeg"
    jpeg_quality: int = 90
    # RealSense only: the serial number to open ("" = the only camera present).
    serial: str = ""

    def __post_init__(self):
        require(bool(_NAME.match(self.name)), "camera.name", "must match [A-Za-z0-9_-]+")
        require(16 <= self.width <= 4096 and 16 <= self.height <= 4096, "camera.width/height",
                "must be within 16..4096 px")
        require(1 <= self.fps <= 90, "camera.fps", "must be within 1..90")
        require(1 <= self.jpeg_quality <= 100, "camera.jpeg_quality", "must be within 1..100")


@dataclass(frozen=True)
class TwinConfig:
    # Task name from the twin's registry (`ecot-agent twin tasks` lists them).
    task: str = "pick_place_cube"
    # Physics rate of the twin; the Cartesian controller runs at this rate.
    physics_hz: int = 1000
    # franka-node's state rate.
    state_hz: int = 100
    # Seed of the first episode; episode i uses seed + i.
    seed: int = 0
    # Run physics no faster than real time (the agent is real-time; tests may run faster).
    realtime: bool = True
    # The node's translational `budget` (velocity, acceleration; norms). franka-node's default is
    # [0.3, 0.5]; its README recommends 1.5 m/s^2 where stops must be short (0.275 s from full
    # speed instead of 0.625 s); the twin uses that. Configure the real node the same way (see docs/runbook.md); the
    # safety layer's hold decelerates at safety.max_accel_mps2, which must not exceed this.
    budget_velocity_mps: float = 0.3
    budget_accel_mps2: float = 1.5

    def __post_init__(self):
        require(self.physics_hz >= 500, "twin.physics_hz", "must be at least 500 Hz")
        require(0 < self.budget_velocity_mps <= 1.7, "twin.budget_velocity_mps",
                "must be within (0, 1.7] m/s (Panda's limit)")
        require(0 < self.budget_accel_mps2 <= 13.0, "twin.budget_accel_mps2",
                "must be within (0, 13] m/s^2 (Panda's limit)")
        require(10 <= self.state_hz <= 1000, "twin.state_hz", "must be within 10..1000 Hz")


@dataclass(frozen=True)
class PolicyConfig:
    # `expert`: the twin's scripted expert (sim only); `reasoner`: the ECoT reasoning worker.
    kind: Literal["expert", "reasoner"] = "expert"
    # Control rate of the policy's actions (Bridge data: 5 Hz).
    rate_hz: float = 5.0
    # An action older than this is never applied (the executor holds instead).
    action_ttl_s: float = 0.5
    # Reasoner: a step's frame is captured at least this long after the previous action was
    # published, so the policy sees the arm after that action has moved it (the executor
    # applies it within a tick; a 3 cm step at 0.25 m/s takes 0.2-0.3 s). A policy trained on
    # demonstrations that observe each state one 5 Hz period after the last action (the twin's
    # recorder, Bridge) otherwise acts on the state before its own last action: every step
    # lands on top of the one before. 0: the newest frame at once (steps back to back).
    settle_s: float = 0.0
    # Reasoner, a checkpoint with a stage head (models/stage.py): the frames in a row on which
    # the head must pick one new step of the plan before SUBTASK moves to it (1: every frame's
    # pick). Near a state boundary the head can flip between two steps every frame and their
    # actions undo each other (agent/reasoner/stagehold.py).
    stage_confirm_steps: int = 1
    # Reasoner, a checkpoint with layout heads: a name the heads listed the same number of times
    # on each of this many frames keeps that count while one of its objects is still seen, the
    # hidden ones at their last boxes (the arm over one of two red cubes hides it; the traces
    # list it). 0: each frame's heads as read (agent/reasoner/layoutmemory.py).
    layout_memory_frames: int = 0
    # Reasoner: once the action's hand changes (open <-> closed) it keeps the new hand for this
    # many steps in all, whatever the policy decodes, so the gripper finishes its motion before
    # the policy reads its opening again (agent/reasoner/handhold.py). 0 or 1: as decoded.
    hand_hold_steps: int = 0
    # Reasoner, a checkpoint with layout heads: they also read four copies of the frame moved
    # this many pixels diagonally, and each object's centre and the gripper's pixel are the
    # readings' mean: a head's error moves with where an object falls in its 32 px patch, and
    # the mean cuts the frames placing the target 4 px (~2 cm) off near the gripper from about
    # half to under a third (agent/reasoner/layoutshift.py), but twin-v4 solved no more layouts
    # with it (docs/training.md, "Session 47"). Costs four more tower passes a step. 0: off.
    heads_shift_px: int = 0
    # Reasoner: the checkpoint directory (HF layout), or `twin` / `tiny` for the shipped ones.
    model: str = "twin"
    engine: Literal["transformers", "vllm"] = "transformers"
    mode: str = "fast-async"
    # Reasoner: the key in dataset_statistics.json used to un-normalise actions.
    unnorm_key: str = ""
    device: Literal["cpu", "cuda"] = "cpu"
    # Reasoner: a twin checkpoint that ships layout heads (heads.safetensors) has them write
    # VISIBLE OBJECTS and GRIPPER POSITION's first point off the vision tower, the decoder the
    # rest (agent/reasoner/models/heads.py); false: the decoder writes them too.
    layout_heads: bool = True
    # Reasoner: the nice value of its model threads (0..19; the bus's threads keep theirs). The
    # model is the one CPU hog; at nice 10 the executor's receiving threads, the twin and the
    # camera preempt it whenever they wake (`bench executor` on 2 cores: action delivery to the
    # executor p99 19 -> 10-12 ms, capture-to-command overhead p99 33 -> 19-23 ms). The cost on a
    # CPU-only twin run: the model gets less of the cores (closed-loop ecot 753 -> 874 ms a step,
    # twin-v1, 2 cores); on a robot PC the model runs on the GPU. 0 turns it off.
    cpu_nice: int = 10
    # Reasoner: the action's rotation. `policy`: as the policy decoded it; `hold`: replaced by
    # the step back to the ready pose's orientation (the hand pointing down), before the safety
    # filter; `auto`: `hold` for a position-only checkpoint (config.json "position_only": a twin
    # policy trained on `--no-turn` demonstrations), else `policy` (agent/reasoner/orientation.py).
    rotation: Literal["auto", "policy", "hold"] = "auto"
    # Reasoner: the action's hand. `policy`: as decoded; `move`: as the trace's MOVE names it
    # where it names it ("close gripper" / "open gripper"), else as decoded
    # (agent/reasoner/handmove.py).
    hand: Literal["policy", "move"] = "policy"

    def __post_init__(self):
        from .reasoner.schedulers import SCHEDULERS  # the explicit registry; no torch
        if self.mode not in SCHEDULERS:
            from .configload import closest
            raise ConfigError(f"policy.mode: {self.mode!r} is not a reasoning mode"
                              f"{closest(self.mode, SCHEDULERS)}; modes: {', '.join(SCHEDULERS)}")
        require(0.5 <= self.rate_hz <= 50, "policy.rate_hz", "must be within 0.5..50 Hz")
        require(0.05 <= self.action_ttl_s <= 2.0, "policy.action_ttl_s",
                "must be within 0.05..2 s; a stale action must never move the arm")
        require(0 <= self.settle_s <= 1.0, "policy.settle_s",
                "must be within 0..1 s (the wait after an action before the next frame)")
        require(0 <= self.cpu_nice <= 19, "policy.cpu_nice", "must be within 0..19")
        from .reasoner.stagehold import MAX_CONFIRM_STEPS  # torch-free
        require(1 <= self.stage_confirm_steps <= MAX_CONFIRM_STEPS, "policy.stage_confirm_steps",
                f"must be within 1..{MAX_CONFIRM_STEPS} frames (1: no hold)")
        from .reasoner.layoutmemory import MAX_MEMORY_FRAMES  # torch-free
        require(0 <= self.layout_memory_frames <= MAX_MEMORY_FRAMES,
                "policy.layout_memory_frames",
                f"must be within 0..{MAX_MEMORY_FRAMES} frames (0: off)")
        from .reasoner.handhold import MAX_HOLD_STEPS  # torch-free
        require(0 <= self.hand_hold_steps <= MAX_HOLD_STEPS, "policy.hand_hold_steps",
                f"must be within 0..{MAX_HOLD_STEPS} steps (0 or 1: off)")
        from .reasoner.layoutshift import MAX_SHIFT_PX  # torch-free
        require(0 <= self.heads_shift_px <= MAX_SHIFT_PX, "policy.heads_shift_px",
                f"must be within 0..{MAX_SHIFT_PX} px (0: the frame's own reading)")


@dataclass(frozen=True)
class ExecutorConfig:
    # Control loop rate (monotonic clock); each tick sends at most one goal.
    rate_hz: float = 50.0
    # The client's pacing of targets toward the goal (franka_node.CartesianTargets).
    max_velocity_mps: float = 0.25
    max_angular_velocity_radps: float = 0.8
    lead_m: float = 0.03
    angular_lead_rad: float = 0.15
    # Sim only: the supervisor arms the executor at each episode start (it is the operator).
    # A real arm is armed by a person with `ecot-agent arm`.
    arm_on_start: bool = False
    # Gripper: open width and grasp force.
    gripper_open_width_m: float = 0.08
    gripper_grasp_force_n: float = 20.0
    # SCHED_FIFO priority of the control loop's thread (0: the default scheduler). libfranka's
    # setup asks for a real-time kernel and RT priority for the control process; the loop sleeps
    # between ticks, so it takes a core only while it ticks. Needs root or RLIMIT_RTPRIO (the
    # systemd unit's LimitRTPRIO); refused, the executor warns once and runs unprioritised.
    realtime_priority: int = 20
    # What an action's translation is relative to (agent/executor/core.py). `measured`: the TCP
    # measured when it is applied. `capture`: the TCP measured at its frame's capture (what the
    # policy saw, and what its training data's deltas mean), re-expressed from the pose measured
    # now before the safety filter clamps it: a slow policy's step otherwise lands one step
    # late (the arm finished the previous action in between).
    delta_from: Literal["measured", "capture"] = "measured"

    def __post_init__(self):
        require(5 <= self.rate_hz <= 200, "executor.rate_hz", "must be within 5..200 Hz")
        require(0 <= self.realtime_priority <= 98, "executor.realtime_priority",
                "must be within 0..98 (0: off; 99 is left to the kernel's own threads)")
        require(0 < self.max_velocity_mps <= 0.25, "executor.max_velocity_mps",
                "must be within (0, 0.25] m/s (ISO 10218-1 reduced speed)")
        require(0 < self.max_angular_velocity_radps <= 2.5, "executor.max_angular_velocity_radps",
                "must be within (0, 2.5] rad/s (Panda's rotational limit)")
        require(0 < self.lead_m < 0.05, "executor.lead_m",
                "must be within (0, 0.05) m: under franka-node's max_lead")
        require(0 < self.gripper_open_width_m <= 0.08, "executor.gripper_open_width_m",
                "must be within (0, 0.08] m (the Franka Hand)")


@dataclass(frozen=True)
class LoggerConfig:
    enabled: bool = True
    # One MCAP file per episode in this directory.
    dir: str = "runs"
    # MCAP chunk compression: JPEG frames do not compress further, so lz4 is the cheap default.
    compression: Literal["none", "lz4", "zstd"] = "lz4"
    # A chunk is closed at this many uncompressed bytes, or after `flush_s`, whichever is first.
    chunk_bytes: int = 4 << 20
    # After `kill -9` of the logger, at most this many seconds are lost (the open chunk).
    flush_s: float = 1.0
    # Long episodes are split into parts of at most this size or this duration.
    rotate_bytes: int = 1 << 30
    rotate_s: float = 600.0
    # All MCAP files under `dir` stay under this total; the oldest are deleted first. 0: off.
    disk_budget_bytes: int = 50 << 30
    # After an episode's end event, keep writing for this long (late actions, commands).
    drain_s: float = 0.3
    # Frames waiting for the disk; beyond this the oldest frame is dropped (never other topics).
    queue_frames: int = 90
    # A hard cap on queued non-frame messages (memory safety); reaching it is logged as an error.
    queue_messages: int = 100_000
    # Foxglove WebSocket live view (foxglove-sdk), loopback by default.
    live: bool = False
    live_host: str = "127.0.0.1"
    live_port: int = 8765
    # Also record franka-node's raw arm state from `arm.endpoint`, at most at this rate. 0: off.
    arm_state_hz: float = 0.0

    def __post_init__(self):
        require(self.chunk_bytes >= 64 << 10, "logger.chunk_bytes", "must be at least 64 KiB")
        require(0.1 <= self.flush_s <= 10, "logger.flush_s", "must be within 0.1..10 s")
        require(self.rotate_bytes >= 16 << 20, "logger.rotate_bytes", "must be at least 16 MiB")
        require(self.rotate_s >= 10, "logger.rotate_s", "must be at least 10 s")
        require(self.disk_budget_bytes == 0 or self.disk_budget_bytes >= self.rotate_bytes,
                "logger.disk_budget_bytes", "must be 0 (off) or at least logger.rotate_bytes")
        require(self.queue_frames >= 1 and self.queue_messages >= 1000, "logger.queue_*",
                "queue_frames must be >= 1 and queue_messages >= 1000")
        require(1 <= self.live_port <= 65535, "logger.live_port", "must be a TCP port")
        require(self.arm_state_hz >= 0, "logger.arm_state_hz", "must be >= 0 (0: off)")


@dataclass(frozen=True)
class EpisodeConfig:
    count: int = 1
    # An episode that has not succeeded by then ends as a failure.
    max_duration_s: float = 60.0
    # ... or after this many policy actions (0: no step limit), as LIBERO bounds an episode in
    # steps: a slow policy then gets as many moves as a fast one (its episode takes longer).
    max_steps: int = 0
    # The instruction; empty: the twin task's own.
    instruction: str = ""

    def __post_init__(self):
        require(self.count >= 1, "episodes.count", "must be at least 1")
        require(self.max_duration_s > 0, "episodes.max_duration_s", "must be positive")
        require(isinstance(self.max_steps, int) and self.max_steps >= 0, "episodes.max_steps",
                "must be a whole number >= 0 (0: no step limit)")


@dataclass(frozen=True)
class SupervisorConfig:
    # Seconds each worker gets to report healthy (its liveliness token) after start.
    start_timeout_s: float = 60.0
    # Restart backoff: first delay, doubling up to the max; give up after this many restarts.
    restart_backoff_s: float = 0.5
    restart_backoff_max_s: float = 8.0
    max_restarts: int = 5


@dataclass(frozen=True)
class AgentConfig:
    # `sim`: the MuJoCo twin serves the arm and the camera; `real`: franka-node and a D455.
    mode: Literal["sim", "real"] = "sim"
    # Namespace of every key: ecot/<robot>/...
    robot: str = "panda1"
    bus: BusConfig = field(default_factory=BusConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    twin: TwinConfig = field(default_factory=TwinConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    episodes: EpisodeConfig = field(default_factory=EpisodeConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    def __post_init__(self):
        require(bool(_NAME.match(self.robot)), "robot", "must match [A-Za-z0-9_-]+")
        if self.mode == "real":
            require(self.camera.driver == "realsense", "camera.driver",
                    "mode real needs the realsense driver (twin frames would be fiction)")
            require(self.policy.kind == "reasoner", "policy.kind",
                    "the expert reads the twin's privileged state; mode real needs `reasoner`")
            require(not self.executor.arm_on_start, "executor.arm_on_start",
                    "a real arm is armed by the operator (`ecot-agent arm`); set it to false")
        else:
            require(self.camera.driver == "twin", "camera.driver", "mode sim renders the camera: "
                    "set it to `twin`")
            require(self.safety.max_accel_mps2 <= self.twin.budget_accel_mps2 + 1e-9,
                    "safety.max_accel_mps2", f"{self.safety.max_accel_mps2} m/s^2 is above the "
                    f"twin node's budget ({self.twin.budget_accel_mps2} m/s^2): a hold would "
                    "overshoot; raise twin.budget_accel_mps2 or lower the safety limit")


def load_config(path: str | Path) -> AgentConfig:
    """The `AgentConfig` in the YAML file `path`; `ConfigError` with the key and the fix."""
    return load_dataclass(AgentConfig, read_yaml(Path(path)), where=str(path))
