"""Typed, versioned bus messages and their msgpack codec. No pickle anywhere.

Every message is a msgpack map `{"_t": <type>, "_v": <version>, <fields>...}`. `decode(payload,
Type)` returns a `Type` or raises `MessageError` (wrong type, wrong version, missing or extra
fields, wrong field types): receivers count and drop those, they never crash.

Timestamps: `*_mono_ns` is `time.monotonic_ns()` of the host that stamped it (durations, same-host
latency); `*_wall_ns` is `time.time_ns()` (cross-host, approximate). Units are in the names.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, get_type_hints

import msgpack


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type and version."""


def now_ns() -> tuple[int, int]:
    """(monotonic ns, wall ns), taken together."""
    return time.monotonic_ns(), time.time_ns()


@dataclass(frozen=True)
class Message:
    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    def encode(self) -> bytes:
        body = {"_t": self.TYPE, "_v": self.VERSION}
        for f in dataclasses.fields(self):
            body[f.name] = _plain(getattr(self, f.name))
        return msgpack.packb(body, use_bin_type=True)

    def to_dict(self) -> dict:
        """Plain fields (bytes left out), for JSON logs."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if not isinstance(getattr(self, f.name), (bytes, bytearray, memoryview))}


def _plain(v: Any) -> Any:
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, memoryview):
        return bytes(v)
    return v


_CHECKS = {int: (int,), float: (int, float), str: (str,), bool: (bool,), bytes: (bytes,),
           list: (list,), dict: (dict,)}


def decode(payload: bytes | bytearray | memoryview, cls: type[Message]) -> Message:
    """The `cls` message in `payload`; `MessageError` with the reason otherwise."""
    try:
        body = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several types for truncated or garbled input
        raise MessageError(f"not msgpack: {type(e).__name__}: {e}") from None
    if not isinstance(body, dict):
        raise MessageError("not a message map")
    if body.get("_t") != cls.TYPE:
        raise MessageError(f"type {body.get('_t')!r}, expected {cls.TYPE!r}")
    if body.get("_v") != cls.VERSION:
        raise MessageError(f"{cls.TYPE} version {body.get('_v')!r}, expected {cls.VERSION}")
    hints, kwargs = _hints(cls), {}
    for f in dataclasses.fields(cls):
        if f.name not in body:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise MessageError(f"{cls.TYPE}: missing field {f.name!r}")
        value, hint = body[f.name], hints[f.name]
        kwargs[f.name] = _check(cls.TYPE, f.name, value, hint)
    extra = set(body) - set(kwargs) - {"_t", "_v"} - {f.name for f in dataclasses.fields(cls)}
    if extra:
        raise MessageError(f"{cls.TYPE}: unknown fields {sorted(extra)}")
    return cls(**kwargs)


_HINTS: dict[type, dict] = {}


def _hints(cls) -> dict:
    if cls not in _HINTS:
        _HINTS[cls] = get_type_hints(cls)
    return _HINTS[cls]


def _check(type_name: str, name: str, value: Any, hint: Any) -> Any:
    optional = getattr(hint, "__args__", None) and type(None) in hint.__args__
    if optional:
        if value is None:
            return None
        hint = next(a for a in hint.__args__ if a is not type(None))
    base = getattr(hint, "__origin__", hint)
    if base is tuple:
        if not isinstance(value, list):
            raise MessageError(f"{type_name}.{name}: expected a list")
        item = hint.__args__[0]
        ok = _CHECKS.get(item, (object,))
        if not all(isinstance(x, ok) and not (item is not bool and isinstance(x, bool)) for x in value):
            raise MessageError(f"{type_name}.{name}: items must be {item.__name__}")
        return tuple(float(x) if item is float else x for x in value)
    ok = _CHECKS.get(base)
    if ok is None:
        return value
    if not isinstance(value, ok) or (base is not bool and isinstance(value, bool)):
        raise MessageError(f"{type_name}.{name}: expected {base.__name__}, got {type(value).__name__}")
    return float(value) if base is float else value


# -- camera ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame(Message):
    """One image: color (`jpeg` or `rgb8`) or depth (`z16`, `depth_scale_m` per unit)."""
    TYPE: ClassVar[str] = "frame"
    seq: int
    camera: str
    # When the image came out of the camera onto the host: the RealSense SDK's frame set
    # arriving, the twin's render done (the device's own exposure and readout are not in it).
    t_capture_mono_ns: int
    t_capture_wall_ns: int
    width: int
    height: int
    encoding: str
    data: bytes
    depth_scale_m: float = 0.0
    # The device's own clock (RealSense hardware timestamp, twin sim time), ms; 0 if none.
    t_device_ms: float = 0.0


@dataclass(frozen=True)
class CameraInfo(Message):
    TYPE: ClassVar[str] = "camera_info"
    camera: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = ()
    depth_scale_m: float = 0.001
    t_wall_ns: int = 0


# -- policy ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Instruction(Message):
    TYPE: ClassVar[str] = "instruction"
    seq: int
    episode_id: str
    text: str
    t_wall_ns: int
    # True: forget cached reasoning (a new episode or a new instruction).
    reset: bool = True


@dataclass(frozen=True)
class Action(Message):
    """A 7-DoF end-effector delta: (dx, dy, dz) m, (droll, dpitch, dyaw) rad as a base-frame
    rotation vector, gripper in [0, 1] with 1 open; meant to be reached in one policy period."""
    TYPE: ClassVar[str] = "action"
    seq: int
    episode_id: str
    frame_seq: int
    delta: tuple[float, ...]
    t_capture_mono_ns: int
    t_capture_wall_ns: int
    t_start_mono_ns: int
    t_ready_mono_ns: int
    t_ready_wall_ns: int
    ttl_s: float
    source: str
    infer_ms: float = 0.0


@dataclass(frozen=True)
class Trace(Message):
    """The reasoning behind one action; `steps` are dicts with `tag`, `text`,
    `tokens_generated`, `tokens_processed`, `ms`, `cache_hit_tokens`."""
    TYPE: ClassVar[str] = "trace"
    seq: int
    episode_id: str
    frame_seq: int
    action_seq: int
    mode: str
    text: str
    steps: tuple[dict, ...] = ()
    t_start_mono_ns: int = 0
    t_ready_mono_ns: int = 0
    t_ready_wall_ns: int = 0


# -- executor --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command(Message):
    """What the executor sent for one tick where the goal changed: the request and the result."""
    TYPE: ClassVar[str] = "command"
    seq: int
    episode_id: str
    action_seq: int  # -1 for a hold with no action
    kind: str  # move | hold | stop
    requested: tuple[float, ...]  # the action's delta (7,), or () for a hold
    sent_delta: tuple[float, ...]  # after the safety filter, (7,) or ()
    goal: tuple[float, ...]  # the absolute TCP goal streamed: xyz m + quaternion xyzw
    measured: tuple[float, ...]  # the measured TCP pose it was computed from
    gripper_open: bool
    clamps: tuple[dict, ...]  # {check, reason, requested, sent}
    action_age_ms: float
    t_capture_mono_ns: int
    t_sent_mono_ns: int
    t_sent_wall_ns: int


@dataclass(frozen=True)
class ExecutorStatus(Message):
    TYPE: ClassVar[str] = "executor_status"
    t_mono_ns: int
    t_wall_ns: int
    state: str  # disarmed | holding | moving | stopped | estop
    armed: bool
    reason: str
    episode_id: str
    last_action_seq: int
    ticks: int
    overruns: int
    stale_drops: int
    malformed: int
    # Measured TCP pose (xyz m + quaternion xyzw) and speed, from the arm's state.
    ee_pose: tuple[float, ...] = ()
    ee_speed_mps: float = 0.0
    gripper_width_m: float = 0.0
    # Actions dropped: older or equal sequence numbers, another episode's, implausible jumps.
    old_seq: int = 0
    other_episode: int = 0
    seq_jumps: int = 0
    engage_failures: int = 0
    # How late the scheduled ticks ran, over the last 500: {"p50", "p99", "max"} in ms.
    tick_late_ms: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SafetyEvent(Message):
    TYPE: ClassVar[str] = "safety_event"
    t_mono_ns: int
    t_wall_ns: int
    kind: str
    detail: str
    source: str
    requested: tuple[float, ...] = ()
    sent: tuple[float, ...] = ()


@dataclass(frozen=True)
class EStop(Message):
    TYPE: ClassVar[str] = "estop"
    t_wall_ns: int
    source: str
    reason: str


# -- supervisor and twin ---------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeEvent(Message):
    TYPE: ClassVar[str] = "episode"
    episode_id: str
    index: int
    event: str  # start | end
    task: str
    instruction: str
    t_wall_ns: int
    success: bool = False
    duration_s: float = 0.0
    steps: int = 0
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TwinState(Message):
    """Twin-only, privileged: what the scripted expert and the supervisor may read."""
    TYPE: ClassVar[str] = "twin_state"
    t_sim_s: float
    t_mono_ns: int
    episode_id: str
    task: str
    ee_pose: tuple[float, ...]  # xyz m + quaternion xyzw
    gripper_width_m: float
    objects: dict  # name -> [x, y, z, qx, qy, qz, qw]
    success: bool
    info: dict = field(default_factory=dict)


REGISTRY: dict[str, type[Message]] = {cls.TYPE: cls for cls in (
    Frame, CameraInfo, Instruction, Action, Trace, Command, ExecutorStatus, SafetyEvent, EStop,
    EpisodeEvent, TwinState)}
