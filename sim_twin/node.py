"""franka-node's transport, for the twin: its own Zenoh session (peer, listening on the arm
endpoint, multicast scouting off, link lease 1 s), the key space `franka/<arm>/*` and
`franka/node/<name>/status`, feeding an `ArmMachine`. Callbacks decode and post without
blocking; the arm thread does the rest."""

from __future__ import annotations

import json
import logging
import threading
import time

import zenoh

from . import wire
from .machine import ArmMachine

log = logging.getLogger("sim_twin.node")

VERBS = ("acquire", "release", "enable", "stop", "recover", "home", "gripper_home",
         "gripper_stop")
NODE_VERSION = "0.1.0"
STATUS_PERIOD_S = 1.0


class NodeError(RuntimeError):
    """The node could not start (a port in use, a bad endpoint)."""


def node_config(endpoint: str, lease_ms: int = 1000) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(lease_ms))
    return conf


def open_node_session(endpoint: str) -> zenoh.Session:
    try:
        return zenoh.open(node_config(endpoint))
    except zenoh.ZError as e:
        text = " ".join(str(e).split())
        if "in use" in text.lower():
            raise NodeError(f"arm.endpoint {endpoint}: the port is already in use (another twin "
                            f"or franka-node running?)") from None
        raise NodeError(f"arm.endpoint {endpoint}: cannot listen: {text[:200]}") from None


def deferred_reply(query):
    """(request bytes, reply(body)): a query answered later from another thread; the reply
    finishes the query."""
    payload = query.payload.to_bytes() if query.payload is not None else b""
    key = query.key_expr

    def reply(body: bytes) -> None:
        try:
            query.reply(key, body)
        finally:
            query.drop()

    return payload, reply


class NodeServer:
    """Serves `machine`'s arm on `session` until `close()`."""

    def __init__(self, session: zenoh.Session, machine: ArmMachine, node_name: str = "twin"):
        self.session, self.machine, self.node_name = session, machine, node_name
        self.arm = machine.params.name
        self.stopping = threading.Event()
        self._entities: list = []
        self._threads: list[threading.Thread] = []
        self._started = time.monotonic()

    def start(self) -> None:
        s, arm, m = self.session, self.arm, self.machine
        drop = {"congestion_control": zenoh.CongestionControl.DROP}
        state_pub = s.declare_publisher(f"franka/{arm}/state", express=True, **drop)
        gripper_pub = s.declare_publisher(f"franka/{arm}/gripper/state", **drop)
        episode_pub = s.declare_publisher(f"franka/{arm}/episode", **drop)
        self._status_pub = s.declare_publisher(f"franka/node/{self.node_name}/status", **drop)
        self._entities += [state_pub, gripper_pub, episode_pub, self._status_pub]
        m.attach(state_pub.put, gripper_pub.put, episode_pub.put)
        m.lease_present = self._lease_present
        self._entities.append(s.declare_subscriber(f"franka/{arm}/target", self._on_target))
        self._entities.append(s.declare_subscriber(f"franka/{arm}/gripper/target",
                                                   self._on_gripper))
        for verb in VERBS:
            self._entities.append(s.declare_queryable(f"franka/{arm}/cmd/{verb}",
                                                      self._on_query(verb)))
        self._entities.append(s.liveliness().declare_subscriber(
            f"franka/{arm}/lease/*", self._on_lease, history=True))
        self._spawn("franka-arm", lambda: m.run(self.stopping))
        self._spawn("franka-status", self._status_loop)

    def _spawn(self, name, target) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _on_target(self, sample) -> None:
        received = time.monotonic_ns()
        try:
            msg = wire.decode_target(sample.payload.to_bytes())
        except wire.WireError as e:
            self.machine.decode_failures += 1
            log.debug("arm %s: %s", self.arm, e)
            return
        self.machine.post("target", msg, received)

    def _on_gripper(self, sample) -> None:
        try:
            msg = wire.decode_gripper(sample.payload.to_bytes())
        except wire.WireError as e:
            self.machine.decode_failures += 1
            log.debug("arm %s: %s", self.arm, e)
            return
        self.machine.post("gripper", msg)

    def _on_query(self, verb):
        def handler(query) -> None:
            payload, reply = deferred_reply(query)
            self.machine.post("cmd", verb, payload, reply)
        return handler

    def _on_lease(self, sample) -> None:
        text = str(sample.key_expr).rsplit("/", 1)[-1]
        if not text.isdigit() or not 0 < int(text) < 2**32:
            return
        kind = "lease_lost" if sample.kind == zenoh.SampleKind.DELETE else "lease_alive"
        self.machine.post(kind, int(text))

    def _lease_present(self, client: int) -> bool:
        """Asks Zenoh whether `lease/<client>` is alive now (on the arm thread, ~1 ms)."""
        replies = self.session.liveliness().get(f"franka/{self.arm}/lease/{client}",
                                                timeout=0.5)
        return any(reply.ok is not None for reply in replies)

    def status(self) -> dict:
        return {"node": self.node_name, "version": NODE_VERSION,
                "uptime_s": int(time.monotonic() - self._started),
                "arms": [self.machine.status_snapshot]}

    def _status_loop(self) -> None:
        while not self.stopping.wait(STATUS_PERIOD_S):
            self._status_pub.put(json.dumps(self.status(), separators=(",", ":")))

    def close(self) -> None:
        self.stopping.set()
        for thread in self._threads:
            thread.join(timeout=3.0)
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError as e:  # the session is already closed: nothing to release
                log.debug("undeclare: %s", e)
        self._entities.clear()
