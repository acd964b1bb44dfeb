"""Bus messages: round trips; malformed, truncated and wrong-version payloads are refused."""

import msgpack
import pytest

from agent.bus.messages import REGISTRY, Action, Frame, MessageError, decode


def action(**kw):
    base = dict(seq=1, episode_id="e", frame_seq=3, delta=(0.01, 0, 0, 0, 0, 0, 1.0),
                t_capture_mono_ns=1, t_capture_wall_ns=2, t_start_mono_ns=3, t_ready_mono_ns=4,
                t_ready_wall_ns=5, ttl_s=0.5, source="expert")
    base.update(kw)
    return Action(**base)


def test_round_trip():
    a = action()
    assert decode(a.encode(), Action) == a


def test_frame_bytes_round_trip():
    f = Frame(seq=1, camera="front", t_capture_mono_ns=1, t_capture_wall_ns=2, width=2, height=1,
              encoding="rgb8", data=bytes(range(6)))
    assert decode(f.encode(), Frame).data == bytes(range(6))


def test_truncated_is_refused():
    with pytest.raises(MessageError):
        decode(action().encode()[:-4], Action)


def test_wrong_version_is_refused():
    body = msgpack.unpackb(action().encode())
    body["_v"] = 99
    with pytest.raises(MessageError, match="version"):
        decode(msgpack.packb(body), Action)


def test_wrong_type_is_refused():
    f = Frame(seq=1, camera="c", t_capture_mono_ns=1, t_capture_wall_ns=2, width=1, height=1,
              encoding="rgb8", data=b"abc")
    with pytest.raises(MessageError, match="type"):
        decode(f.encode(), Action)


def test_wrong_field_type_is_refused():
    body = msgpack.unpackb(action().encode())
    body["delta"] = ["x"] * 7
    with pytest.raises(MessageError, match="delta"):
        decode(msgpack.packb(body), Action)
    body["delta"], body["seq"] = [0.0] * 7, "one"
    with pytest.raises(MessageError, match="seq"):
        decode(msgpack.packb(body), Action)


def test_unknown_field_is_refused():
    body = msgpack.unpackb(action().encode())
    body["surprise"] = 1
    with pytest.raises(MessageError, match="unknown"):
        decode(msgpack.packb(body), Action)


@pytest.mark.parametrize("payload", [b"", b"\x00", b"\xff" * 10, b"not msgpack at all"])
def test_garbage_is_refused(payload):
    with pytest.raises(MessageError):
        decode(payload, Action)


def test_registry_is_complete():
    assert {"frame", "action", "trace", "command", "executor_status", "safety_event", "estop",
            "episode", "twin_state", "instruction", "camera_info"} <= set(REGISTRY)
