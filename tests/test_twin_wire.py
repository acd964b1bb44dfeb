"""The twin's wire codec against the samples of franka-node's `tests/wire.json` and against the
client's own decoder (franka-node-client 0.4.0)."""

import json

import numpy as np
import pytest
from franka_node import _wire as client_wire

from sim_twin import wire

# Samples from crates/franka-node/tests/wire.json (franka-rs), hex and the values they hold.
TARGET_HEX = ("010201000d0c0b0a08070605040302011817161514131211000000000000e03f000000000000f4bf"
              "0000000000000640000000000000c03f000000000000d8bf000000000000e43f000000000000ec3f")
GRIPPER_HEX = "010200000d0c0b0a08070605040302011817161514131211c3f5285c8fc2a53f0000000000002940"
GRIPPER_STATE_HEX = ("010b00000d0c0b0a2827262524232221333333333333a33f7b14ae47e17aa43f7b14ae47e17a"
                     "b43f")
CLIENT_ID, SEQ, T_SEND, T_NODE = 168496141, 72623859790382856, 1230066625199609624, 2387509390608836392
STATE_VALUES = dict(
    phase=5, robot_mode=4, has_errors=True, flags=3, client_id=CLIENT_ID, seq_accepted=SEQ,
    t_send_ns_accepted=T_SEND, t_node_ns=T_NODE, robot_time_ms=3544952156018063160,
    success_rate=0.9375, accepted=4702394921427289928, refused=5859837686836516696,
    dropped=7017280452245743464)


def _series(start, n):
    return [start + i * 0.0625 for i in range(n)]


def state_sample() -> wire.StateFields:
    o_t_ee = np.array(_series(4.0, 16)).reshape(4, 4, order="F")
    return wire.StateFields(q=np.array(_series(1.0, 7)), dq=np.array(_series(2.0, 7)),
                            tau_ext=np.array(_series(3.0, 7)), o_t_ee=o_t_ee,
                            o_f_ext_k=np.array(_series(6.0, 6)), target=np.array(_series(7.0, 7)),
                            **STATE_VALUES)


def test_sizes_are_the_nodes():
    assert (wire.TARGET.size, wire.STATE.size, wire.GRIPPER.size, wire.GRIPPER_STATE.size) == (
        80, 474, 40, 40)
    assert (wire.STATE.size, wire.TARGET.size) == (client_wire.STATE.itemsize,
                                                   client_wire.TARGET.itemsize)


def test_target_sample_decodes():
    msg = wire.decode_target(bytes.fromhex(TARGET_HEX))
    assert (msg.kind, msg.flags, msg.client_id, msg.seq, msg.t_send_ns) == (2, 1, CLIENT_ID, SEQ,
                                                                            T_SEND)
    assert msg.anchor
    assert msg.data == (0.5, -1.25, 2.75, 0.125, -0.375, 0.625, 0.875)
    assert wire.encode_target(msg).hex() == TARGET_HEX


def test_client_target_decodes():
    payload = client_wire.encode_target("cartesian", 7, 9, 11, [0.4, 0, 0.3, 1, 0, 0, 0], True)
    msg = wire.decode_target(payload)
    assert (msg.kind, msg.client_id, msg.seq, msg.t_send_ns, msg.anchor) == (1, 7, 9, 11, True)


def test_gripper_sample_decodes():
    msg = wire.decode_gripper(bytes.fromhex(GRIPPER_HEX))
    assert (msg.kind, msg.client_id, msg.seq, msg.t_send_ns) == (2, CLIENT_ID, SEQ, T_SEND)
    assert (msg.width, msg.force) == (0.0425, 12.5)


def test_state_encodes_the_sample_the_client_reads():
    payload = wire.encode_state(state_sample())
    assert len(payload) == 474
    fields = wire.decode_state(payload)
    assert fields["o_t_ee"] == _series(4.0, 16)  # column-major on the wire
    state = client_wire.decode_state(payload)
    assert (state.phase, state.robot_mode, state.holding, state.joints) == ("homing", "reflex",
                                                                             True, True)
    assert state.holder == CLIENT_ID and state.seq_accepted == SEQ
    assert state.refused == STATE_VALUES["refused"] and state.t_node_ns == T_NODE
    assert state.O_T_EE[0, 1] == 4.25  # column-major: element (0, 1) is the fifth value


def test_gripper_state_encodes_the_sample():
    payload = wire.encode_gripper_state(11, CLIENT_ID, T_NODE, 0.0375, 0.04, 0.08)
    assert payload.hex() == GRIPPER_STATE_HEX
    state = client_wire.decode_gripper_state(payload)
    assert state.calibrated and state.is_grasped and not state.moving and state.fault


@pytest.mark.parametrize("payload,error", [
    (b'{"client_id":7}', None),
    (b'{"client_id":7,"mode":"joints","speed":0.3,"episode":"pick-0042"}', None),
    (b'{"client_id":7,"colour":1}', "unknown field `colour`"),
    (b'{"client_id":7,"episode":"a b"}', "must match"),
    (b'{"client_id":-1}', "client_id"),
    (b"nope", "bad request"),
])
def test_requests(payload, error):
    if error is None:
        assert wire.decode_request(payload).client_id == 7
    else:
        with pytest.raises(wire.WireError, match=error):
            wire.decode_request(payload)


def test_client_request_and_replies_match_the_samples():
    request = client_wire.encode_request(7, mode="joints", speed=0.3, episode="pick-0042").encode()
    assert request == b'{"client_id":7,"mode":"joints","speed":0.3,"episode":"pick-0042"}'
    assert wire.decode_request(request).mode == "joints"
    assert wire.reply() == b'{"ok":true}'
    assert wire.reply("held by 7") == b'{"ok":false,"error":"held by 7"}'
    assert json.loads(wire.reply("no lease")) == {"ok": False, "error": "no lease"}


@pytest.mark.parametrize("mutate", [lambda b: b[:-1], lambda b: b"\x02" + b[1:]])
def test_wrong_length_or_version_is_refused(mutate):
    with pytest.raises(wire.WireError):
        wire.decode_target(mutate(bytes.fromhex(TARGET_HEX)))
