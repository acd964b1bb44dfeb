"""franka-node's wire format, the node's side: the four fixed layouts (little-endian, packed),
the codes, and the `cmd/*` JSON. The layouts are the README's `struct` strings; the tests pin
them to `crates/franka-node/tests/wire.json` and to the client's own decoder."""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass

import numpy as np

VERSION = 1
KIND_CARTESIAN, KIND_JOINTS = 1, 2
KIND_NAMES = {KIND_CARTESIAN: "cartesian", KIND_JOINTS: "joints"}
GRIPPER_WIDTH, GRIPPER_GRASP = 1, 2
TARGET_ANCHOR = 1
FLAG_HOLDING, FLAG_JOINTS = 1, 2
GRIPPER_CALIBRATED, GRIPPER_GRASPED, GRIPPER_MOVING, GRIPPER_FAULT = 1, 2, 4, 8
PHASES = ("idle", "acquired", "active", "stopping", "faulted", "homing")
IDLE, ACQUIRED, ACTIVE, STOPPING, FAULTED, HOMING = range(6)
ROBOT_MODE_IDLE, ROBOT_MODE_MOVE = 1, 2

TARGET = struct.Struct("<BBHIQQ7d")
STATE = struct.Struct("<BBBBHIQQQQd7d7d7d16d6d7dQQQ")
GRIPPER = struct.Struct("<BBHIQQdd")
GRIPPER_STATE = struct.Struct("<BBHIQddd")
assert (TARGET.size, STATE.size, GRIPPER.size, GRIPPER_STATE.size) == (80, 474, 40, 40)


class WireError(ValueError):
    """Bytes that are not a message of this protocol version (counted as a decode failure)."""


@dataclass(frozen=True)
class TargetMsg:
    kind: int
    flags: int
    client_id: int
    seq: int
    t_send_ns: int
    data: tuple

    @property
    def anchor(self) -> bool:
        return bool(self.flags & TARGET_ANCHOR)


@dataclass(frozen=True)
class GripperMsg:
    kind: int
    client_id: int
    seq: int
    t_send_ns: int
    width: float
    force: float


def _check(buf: bytes, layout: struct.Struct, what: str) -> None:
    if len(buf) != layout.size:
        raise WireError(f"{what}: {len(buf)} bytes, expected {layout.size}")
    if buf[0] != VERSION:
        raise WireError(f"{what}: wire version {buf[0]}, expected {VERSION}")


def decode_target(buf: bytes) -> TargetMsg:
    _check(buf, TARGET, "target")
    _, kind, flags, client, seq, t_send, *data = TARGET.unpack(buf)
    return TargetMsg(kind, flags, client, seq, t_send, tuple(data))


def encode_target(msg: TargetMsg) -> bytes:
    return TARGET.pack(VERSION, msg.kind, msg.flags, msg.client_id, msg.seq, msg.t_send_ns,
                       *msg.data)


def decode_gripper(buf: bytes) -> GripperMsg:
    _check(buf, GRIPPER, "gripper")
    _, kind, _pad, client, seq, t_send, width, force = GRIPPER.unpack(buf)
    return GripperMsg(kind, client, seq, t_send, width, force)


@dataclass(frozen=True)
class StateFields:
    phase: int
    robot_mode: int
    has_errors: bool
    flags: int
    client_id: int
    seq_accepted: int
    t_send_ns_accepted: int
    t_node_ns: int
    robot_time_ms: int
    success_rate: float
    q: np.ndarray
    dq: np.ndarray
    tau_ext: np.ndarray
    o_t_ee: np.ndarray  # 4x4; sent column-major
    o_f_ext_k: np.ndarray
    target: np.ndarray
    accepted: int
    refused: int
    dropped: int


def encode_state(s: StateFields) -> bytes:
    return STATE.pack(
        VERSION, s.phase, s.robot_mode, int(s.has_errors), s.flags, s.client_id, s.seq_accepted,
        s.t_send_ns_accepted, s.t_node_ns, s.robot_time_ms, s.success_rate, *s.q, *s.dq,
        *s.tau_ext, *np.asarray(s.o_t_ee).reshape(16, order="F"), *s.o_f_ext_k, *s.target,
        s.accepted, s.refused, s.dropped)


def decode_state(buf: bytes) -> dict:
    """For tests and tools: the state's fields by name (o_t_ee as the 16 column-major values)."""
    _check(buf, STATE, "state")
    v = STATE.unpack(buf)
    names = ("version", "phase", "robot_mode", "has_errors", "flags", "client_id", "seq_accepted",
             "t_send_ns_accepted", "t_node_ns", "robot_time_ms", "success_rate")
    out = dict(zip(names, v[:11]))
    i = 11
    for name, n in (("q", 7), ("dq", 7), ("tau_ext", 7), ("o_t_ee", 16), ("o_f_ext_k", 6),
                    ("target", 7)):
        out[name], i = list(v[i:i + n]), i + n
    out["accepted"], out["refused"], out["dropped"] = v[i:i + 3]
    return out


def encode_gripper_state(flags: int, client_id: int, t_node_ns: int, width: float,
                         commanded: float, max_width: float) -> bytes:
    return GRIPPER_STATE.pack(VERSION, flags, 0, client_id, t_node_ns, width, commanded, max_width)


# -- cmd/* JSON ------------------------------------------------------------------------------

_EPISODE = re.compile(r"^[A-Za-z0-9_-]{1,128}$")
_FIELDS = ("client_id", "mode", "speed", "episode")


@dataclass(frozen=True)
class CmdRequest:
    client_id: int
    mode: str | None = None
    speed: float | None = None
    episode: str | None = None


def decode_request(payload: bytes) -> CmdRequest:
    """The request, or `WireError` with the reason the node replies with."""
    try:
        body = json.loads(payload or b"{}")
    except (ValueError, UnicodeDecodeError) as e:
        raise WireError(f"bad request: {e}") from None
    if not isinstance(body, dict):
        raise WireError("bad request: expected a JSON object")
    unknown = [k for k in body if k not in _FIELDS]
    if unknown:
        expected = ", ".join(f"`{f}`" for f in _FIELDS)
        raise WireError(f"bad request: unknown field `{unknown[0]}`, expected one of {expected}")
    client = body.get("client_id")
    if isinstance(client, bool) or not isinstance(client, int) or not 0 <= client < 2**32:
        raise WireError("bad request: client_id must be a u32")
    mode = body.get("mode")
    if mode is not None and mode not in ("cartesian", "joints"):
        raise WireError(f"bad request: unknown mode {mode!r}, expected `cartesian` or `joints`")
    speed = body.get("speed")
    if speed is not None and (isinstance(speed, bool) or not isinstance(speed, (int, float))):
        raise WireError("bad request: speed must be a number")
    episode = body.get("episode")
    if episode is not None and (not isinstance(episode, str) or not _EPISODE.match(episode)):
        raise WireError(f"episode {episode!r} must match [A-Za-z0-9_-]{{1,128}}")
    return CmdRequest(client, mode, None if speed is None else float(speed), episode)


def reply(error: str | None = None) -> bytes:
    body = {"ok": True} if error is None else {"ok": False, "error": error}
    return json.dumps(body, separators=(",", ":")).encode()
