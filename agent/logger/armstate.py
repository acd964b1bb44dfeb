"""Optional: franka-node's raw arm state (`franka/<arm>/state`, 474-byte StateMsg), recorded
beside the executor's view of it. A second Zenoh session connects to `arm.endpoint` (peer,
multicast off); samples are thinned to `arm_state_hz` in the callback before they are queued."""

from __future__ import annotations

import json
import logging
import time

import zenoh

from .convert import Record, named_json_schema

log = logging.getLogger("ecot.logger")

ARM_STATE_SCHEMA = named_json_schema("ecot.FrankaArmState", {})


def arm_state_key(arm_name: str) -> str:
    return f"franka/{arm_name}/state"


def arm_state_record(key: str, payload: bytes, log_ns: int) -> Record:
    """The JSON record of one raw state sample; ValueError if it is not a StateMsg."""
    from franka_node._errors import ProtocolError
    from franka_node._wire import decode_state
    try:
        st = decode_state(payload)
    except ProtocolError as e:
        raise ValueError(str(e)) from None
    body = {"phase": st.phase, "robot_mode": st.robot_mode, "has_errors": st.has_errors,
            "holding": st.holding, "q_rad": st.q.tolist(), "dq_radps": st.dq.tolist(),
            "tau_ext_nm": st.tau_ext_hat_filtered.tolist(), "position_m": st.position.tolist(),
            "quaternion_xyzw": st.quaternion.tolist(), "target": st.target.tolist(),
            "success_rate": st.control_command_success_rate, "accepted": st.accepted,
            "refused": st.refused, "dropped": st.dropped, "robot_time_s": st.time,
            "t_node_ns": st.t_node_ns}
    return Record("/" + key, ARM_STATE_SCHEMA, json.dumps(body).encode(), log_ns, log_ns)


class ArmStateTap:
    def __init__(self, cfg, rate_hz: float, queue):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([cfg.arm.endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        self._session = zenoh.open(conf)
        self._period_ns = int(1e9 / rate_hz)
        self._next_ns = 0
        key = arm_state_key(cfg.arm.name)

        def on_sample(sample):
            now = time.monotonic_ns()
            if now < self._next_ns:
                return
            self._next_ns = now + self._period_ns
            queue.push(key, sample.payload.to_bytes(), True)

        self._sub = self._session.declare_subscriber(key, on_sample)
        log.info("logger: recording %s from %s at up to %.0f Hz", key, cfg.arm.endpoint, rate_hz)

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()
