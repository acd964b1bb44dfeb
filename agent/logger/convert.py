"""Bus messages → MCAP records: Foxglove schemas for images, calibration and poses (protobuf,
from foxglove-sdk's own encoders), JSON-schema channels for everything else.

Every record keeps two times: `log_ns` (wall clock when the logger received it) and
`publish_ns` (the source's own wall stamp: capture time for frames, ready time for actions and
traces, send time for commands; the receive time where a message has none).
"""

from __future__ import annotations

import dataclasses
import io
import json
from dataclasses import dataclass
from functools import lru_cache
from typing import get_type_hints

import foxglove.messages as fg

from ..bus import messages as m

MAX_CACHED_ACTIONS = 256


@dataclass(frozen=True)
class SchemaDef:
    name: str
    encoding: str  # protobuf | jsonschema
    data: bytes

    @property
    def message_encoding(self) -> str:
        return "protobuf" if self.encoding == "protobuf" else "json"


@dataclass(frozen=True)
class Record:
    topic: str
    schema: SchemaDef
    data: bytes
    log_ns: int
    publish_ns: int


@lru_cache(maxsize=None)
def foxglove_schema(cls) -> SchemaDef:
    s = cls.get_schema()
    return SchemaDef(s.name, s.encoding, bytes(s.data))


_JSON_TYPES = {int: "integer", float: "number", str: "string", bool: "boolean", dict: "object"}


def _json_type(hint) -> dict:
    origin = getattr(hint, "__origin__", hint)
    if origin is tuple:
        return {"type": "array", "items": _json_type(hint.__args__[0])}
    if origin is list:
        return {"type": "array"}
    return {"type": _JSON_TYPES.get(origin, "object")}


@lru_cache(maxsize=None)
def json_schema(cls, extra: tuple[tuple[str, str], ...] = ()) -> SchemaDef:
    """A JSON schema named `ecot.<Type>` from the message dataclass (bytes fields left out)."""
    hints = get_type_hints(cls)
    props = {f.name: _json_type(hints[f.name]) for f in dataclasses.fields(cls)
             if hints[f.name] is not bytes}
    props.update({name: {"type": kind} for name, kind in extra})
    body = {"title": f"ecot.{cls.__name__}", "type": "object", "properties": props}
    return SchemaDef(f"ecot.{cls.__name__}", "jsonschema", json.dumps(body).encode())


def named_json_schema(name: str, properties: dict) -> SchemaDef:
    body = {"title": name, "type": "object", "properties": properties}
    return SchemaDef(name, "jsonschema", json.dumps(body, sort_keys=True).encode())


LATENCY_SCHEMA = named_json_schema("ecot.LatencySpan", {
    k: {"type": "number"} for k in ("capture_to_start_ms", "start_to_ready_ms",
                                    "ready_to_sent_ms", "capture_to_sent_ms")}
    | {"action_seq": {"type": "integer"}, "frame_seq": {"type": "integer"}})
FRAME_META_SCHEMA = named_json_schema("ecot.FrameMeta", {
    k: {"type": "integer"} for k in ("seq", "t_capture_mono_ns", "t_capture_wall_ns", "width",
                                     "height", "bytes")}
    | {"encoding": {"type": "string"}, "camera": {"type": "string"}})


def _stamp(ns: int) -> fg.Timestamp:
    return fg.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _pose(p) -> fg.Pose:
    return fg.Pose(position=fg.Vector3(x=p[0], y=p[1], z=p[2]),
                   orientation=fg.Quaternion(x=p[3], y=p[4], z=p[5], w=p[6]))


def _json(data: dict) -> bytes:
    return json.dumps(data, separators=(",", ":")).encode()


def publish_ns(msg: m.Message, log_ns: int) -> int:
    for name in ("t_capture_wall_ns", "t_ready_wall_ns", "t_sent_wall_ns", "t_wall_ns"):
        if name == "t_capture_wall_ns" and isinstance(msg, m.Action):
            continue  # an action is published when it is ready; its capture stamp stays in it
        value = getattr(msg, name, 0)
        if value:
            return int(value)
    return log_ns


def jpeg_from_rgb8(data: bytes, width: int, height: int, quality: int = 90) -> bytes:
    from PIL import Image
    out = io.BytesIO()
    Image.frombuffer("RGB", (width, height), data, "raw", "RGB", 0, 1).save(
        out, format="JPEG", quality=quality)
    return out.getvalue()


class Converter:
    """`convert(key, topic, msg, log_ns)` → records. Keeps the last actions to derive latency
    spans (capture → reasoning start → action ready → command sent) at their first command."""

    def __init__(self, root_topic: str):
        self.root = root_topic.rstrip("/")
        self._actions: dict[int, m.Action] = {}
        self._spanned: set[int] = set()

    def convert(self, topic: str, msg: m.Message, log_ns: int) -> list[Record]:
        pub = publish_ns(msg, log_ns)
        if isinstance(msg, m.Frame):
            return self._frame(topic, msg, log_ns, pub)
        if isinstance(msg, m.CameraInfo):
            return [Record(topic, foxglove_schema(fg.CameraCalibration),
                           _calibration(msg, pub).encode(), log_ns, pub)]
        out = [Record(topic, json_schema(type(msg)), _json(msg.to_dict()), log_ns, pub)]
        if isinstance(msg, m.Action):
            self._remember(msg)
        elif isinstance(msg, m.Command):
            if len(msg.goal) == 7:
                out += self._pose(f"{self.root}/executor/goal", "ee_goal", msg.goal, log_ns, pub)
            span = self._span(msg)
            if span is not None:
                out.append(Record(f"{self.root}/latency", LATENCY_SCHEMA, _json(span), log_ns, pub))
        elif isinstance(msg, m.ExecutorStatus) and len(msg.ee_pose) == 7:
            out += self._pose(f"{self.root}/executor/ee_pose", "ee", msg.ee_pose, log_ns, pub)
        return out

    def _frame(self, topic, msg: m.Frame, log_ns, pub) -> list[Record]:
        stamp, frame_id = _stamp(pub), f"camera_{msg.camera}"
        if msg.encoding == "z16":
            img = fg.RawImage(timestamp=stamp, frame_id=frame_id, width=msg.width,
                              height=msg.height, encoding="16UC1", step=2 * msg.width,
                              data=msg.data)
            schema = foxglove_schema(fg.RawImage)
        else:
            data, fmt = msg.data, msg.encoding
            if msg.encoding == "rgb8":
                data, fmt = jpeg_from_rgb8(msg.data, msg.width, msg.height), "jpeg"
            img = fg.CompressedImage(timestamp=stamp, frame_id=frame_id, data=data, format=fmt)
            schema = foxglove_schema(fg.CompressedImage)
        meta = {"seq": msg.seq, "camera": msg.camera, "t_capture_mono_ns": msg.t_capture_mono_ns,
                "t_capture_wall_ns": msg.t_capture_wall_ns, "width": msg.width,
                "height": msg.height, "encoding": msg.encoding, "bytes": len(msg.data)}
        return [Record(topic, schema, img.encode(), log_ns, pub),
                Record(topic + "/meta", FRAME_META_SCHEMA, _json(meta), log_ns, pub)]

    def _pose(self, topic, child, pose, log_ns, pub) -> list[Record]:
        stamp = _stamp(pub)
        in_frame = fg.PoseInFrame(timestamp=stamp, frame_id="base", pose=_pose(pose))
        tf = fg.FrameTransform(timestamp=stamp, parent_frame_id="base", child_frame_id=child,
                               translation=fg.Vector3(x=pose[0], y=pose[1], z=pose[2]),
                               rotation=fg.Quaternion(x=pose[3], y=pose[4], z=pose[5],
                                                      w=pose[6]))
        return [Record(topic, foxglove_schema(fg.PoseInFrame), in_frame.encode(), log_ns, pub),
                Record(f"{self.root}/tf", foxglove_schema(fg.FrameTransform), tf.encode(),
                       log_ns, pub)]

    def _remember(self, action: m.Action) -> None:
        self._actions[action.seq] = action
        if len(self._actions) > MAX_CACHED_ACTIONS:
            oldest = min(self._actions)
            self._actions.pop(oldest)
            self._spanned.discard(oldest)

    def _span(self, cmd: m.Command) -> dict | None:
        action = self._actions.get(cmd.action_seq)
        if action is None or cmd.action_seq in self._spanned or cmd.kind != "move":
            return None
        self._spanned.add(cmd.action_seq)
        ms = 1e-6
        return {"action_seq": action.seq, "frame_seq": action.frame_seq,
                "capture_to_start_ms": (action.t_start_mono_ns - action.t_capture_mono_ns) * ms,
                "start_to_ready_ms": (action.t_ready_mono_ns - action.t_start_mono_ns) * ms,
                "ready_to_sent_ms": (cmd.t_sent_mono_ns - action.t_ready_mono_ns) * ms,
                "capture_to_sent_ms": (cmd.t_sent_mono_ns - action.t_capture_mono_ns) * ms}


def _calibration(info: m.CameraInfo, pub: int) -> fg.CameraCalibration:
    fx, fy, cx, cy = info.fx, info.fy, info.cx, info.cy
    return fg.CameraCalibration(
        timestamp=_stamp(pub), frame_id=f"camera_{info.camera}", width=info.width,
        height=info.height, distortion_model=info.distortion_model, D=list(info.distortion),
        K=[fx, 0, cx, 0, fy, cy, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
        P=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])
