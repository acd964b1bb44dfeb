"""The verbs of one arm (`cmd/*`), and how a session starts and ends: the half of
`ArmMachine` that answers commands. Refusal texts are the node's."""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import wire
from .guard import Guard
from .sim import READY_Q_RAD
from .wire import ACQUIRED, ACTIVE, HOMING, IDLE, STOPPING

log = logging.getLogger("sim_twin.node")

HOME_SPEED_RANGE = (0.05, 0.5)
SETTLE_MAX_S, SETTLE_MIN_S = 2.0, 0.05  # the library's stop settle: about 0.3 s, at most 5 s
Reply = Callable[[bytes], None]


@dataclass
class Counts:
    """Targets since enable, as `StateMsg` carries them."""
    accepted: int = 0
    refused: int = 0
    dropped: int = 0


class Verbs:
    """Mixed into `ArmMachine`; runs on its arm thread."""

    def _command(self, verb: str, payload: bytes, reply: Reply) -> None:
        try:
            request = wire.decode_request(payload)
        except wire.WireError as e:
            return reply(wire.reply(str(e)))
        if verb == "home":
            error = self._start_home(request, reply)
            if error is None:
                return None  # answered when the home ends
        elif verb == "gripper_home":
            error = self._gripper_home(request.client_id, reply)
            if error is None:
                return None
        else:
            handler = {"acquire": self._acquire, "release": self._release,
                       "enable": self._enable, "stop": self._stop_verb,
                       "recover": self._recover, "gripper_stop": self._gripper_stop}[verb]
            error = handler(request)
        log.debug("arm %s: %s from %d: %s", self.params.name, verb, request.client_id,
                  error or "ok")
        return reply(wire.reply(error))

    def _not_allowed(self) -> str:
        return f"not allowed in {wire.PHASES[self.phase]}"

    def _acquire(self, r: wire.CmdRequest) -> str | None:
        if r.client_id not in self.alive:
            return "no lease"
        if self.holder not in (0, r.client_id):
            return f"held by {self.holder}"
        if self.phase == IDLE:
            self.holder = r.client_id
            self._transition(ACQUIRED, f"acquired by {r.client_id}")
            return None
        return None if self.phase == ACQUIRED else self._not_allowed()

    def _release(self, r: wire.CmdRequest) -> str | None:
        if self.holder != r.client_id:
            return f"client {r.client_id} is not the holder"
        if self.phase in (ACTIVE, HOMING):
            return self._not_allowed()
        self.holder = 0
        if self.phase == ACQUIRED:
            self._transition(IDLE, "released")
        return None

    def _enable(self, r: wire.CmdRequest) -> str | None:
        if self.holder != r.client_id:
            return f"client {r.client_id} is not the holder"
        if self.phase not in (IDLE, ACQUIRED):
            return self._not_allowed()
        if r.mode == "joints":
            start = self.sim.start_joints(self.params.joint_budget_fraction)
            kind = wire.KIND_JOINTS
        else:
            start, kind = self.sim.start_cartesian(), wire.KIND_CARTESIAN
        self._begin(kind, start, r.client_id, r.episode)
        self._transition(ACTIVE, f"enabled, {wire.KIND_NAMES[kind]}")
        return None

    def _start_home(self, r: wire.CmdRequest, reply: Reply) -> str | None:
        if self.holder != r.client_id:
            return f"client {r.client_id} is not the holder"
        if self.phase != ACQUIRED:
            return self._not_allowed()
        speed = 0.2 if r.speed is None else r.speed
        if not np.isfinite(speed):
            return "speed must be finite"
        speed = float(np.clip(speed, *HOME_SPEED_RANGE))
        self.sim.start_joints(speed)
        self.sim.set_target(READY_Q_RAD)
        self._begin(wire.KIND_JOINTS, READY_Q_RAD, r.client_id, r.episode)
        self._homing = {"reply": reply, "started_ns": time.monotonic_ns(), "within": 0}
        self._transition(HOMING, f"home at {speed:.2f} of the limits")
        return None

    def _begin(self, kind: int, start, client: int, episode: str | None) -> None:
        self.guard = Guard(self.params.guard, kind, start)
        self.guard.set_holder(client, time.monotonic_ns())
        self.counts, self.accepted_seq, self.holding = Counts(), (0, 0), False
        self.channel_dropped = 0
        self.last_accept_ns = self.last_target_ns = time.monotonic_ns()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        self.episode = episode or f"{self.params.name}-{stamp}"
        self._episode_live = self.episode
        self._episode_sample("start")

    def _episode_sample(self, phase: str) -> None:
        self._publish_episode(json.dumps({"arm": self.params.name, "recording_id": self._episode_live,
                                         "file": None, "t_node_ns": time.monotonic_ns(),
                                         "phase": phase}, separators=(",", ":")))

    def _stop_verb(self, r: wire.CmdRequest) -> str | None:
        if self.phase not in (ACTIVE, HOMING):
            return self._not_allowed()
        return self._end_session("stop command", "home stopped")

    def _end_session(self, why: str, home_outcome: str | None) -> str | None:
        if self.phase == ACTIVE:
            return self._stop_to(why, IDLE)
        if self.phase == HOMING:
            return self._finish_home(why, home_outcome)
        return None

    def _finish_home(self, why: str, outcome: str | None) -> str | None:
        homing, self._homing = self._homing, None
        self._stop_to(why, ACQUIRED)
        if homing is not None:
            homing["reply"](wire.reply(outcome))
        return None

    def _stop_to(self, why: str, landing: int) -> None:
        """The library's stop: decelerate, settle (state publishing pauses), land."""
        self._transition(STOPPING, why)
        self.publish_state()
        self.sim.brake()
        started = time.monotonic()
        while time.monotonic() - started < SETTLE_MAX_S:
            time.sleep(0.01)
            if time.monotonic() - started >= SETTLE_MIN_S and self.sim.settled():
                break
        self.sim.end_session()
        self.guard, self.holding = None, False
        if self._episode_live is not None:
            self._episode_sample("end")
            self._episode_live = None
        self._transition(landing, "stopped")

    def _recover(self, r: wire.CmdRequest) -> str | None:
        if self.phase in (ACTIVE, HOMING):
            return self._not_allowed()
        self._transition(IDLE, "recovered")
        return None

    def _gripper_stop(self, r: wire.CmdRequest) -> str | None:
        self.sim.gripper_stop()
        return None

    def _gripper_home(self, client: int, reply: Reply) -> str | None:
        if client == 0 or client != self.holder:
            return f"client {client} is not the holder"
        if self._gripper_homing:
            return "gripper homing"
        self._gripper_homing = True

        def home():
            self.sim.gripper_width(self.sim.gripper.state().max_width_m)
            deadline = time.monotonic() + 30.0
            while self.sim.gripper.state().moving and time.monotonic() < deadline:
                time.sleep(0.02)
            self._gripper_homing = False
            reply(wire.reply(None))

        threading.Thread(target=home, name="gripper-home", daemon=True).start()
        return None

    def _lease_lost(self, client: int) -> None:
        if self.lease_present(client):
            log.debug("arm %s: a stale loss of %d's lease (it was declared again)",
                      self.params.name, client)
            return
        self.alive.discard(client)
        if client != self.holder:
            return
        self._end_session("lease lost", "lease lost")
        self.holder = 0
        if self.phase == ACQUIRED:
            self._transition(IDLE, "lease lost")
        log.info("arm %s: lease of %d lost", self.params.name, client)

    def _transition(self, to: int, why: str) -> None:
        if to != self.phase:
            log.info("arm %s: %s -> %s (%s)", self.params.name, wire.PHASES[self.phase],
                     wire.PHASES[to], why)
        self.phase = to
