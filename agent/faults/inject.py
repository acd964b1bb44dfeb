"""Fault injectors, all from outside the agent's processes: signals to a worker, publishers of
floods, replays and malformed payloads on the agent's own keys, and `ShadowRelay`, a lossy and
delayed relay that stands in for the policy.

`ShadowRelay` runs the real scripted expert (`python -m sim_twin.expert_worker`, as the
supervisor would) on a shadow robot namespace: it mirrors the twin's state, the camera's colour
frames and the instruction there, and relays the shadow expert's actions back onto the real
action key with drops and delays, unchanged but for their `seq` and `source` (so the
executor's per-source sequence check treats it as a policy of its own). The real policy is
SIGSTOPped meanwhile. Freezing the mirrored frames is a frozen camera as the policy sees it: its
actions keep the last frame's capture stamp.
"""

from __future__ import annotations

import dataclasses
import heapq
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import yaml

from ..bus import messages as m
from ..bus.keys import Keys


def signal_worker(pid: int, sig: int) -> int:
    """Sends `sig` to one worker process by its pid; the monotonic ns it was sent."""
    t = time.monotonic_ns()
    os.kill(pid, sig)
    return t


# -- valid examples and their mutations ------------------------------------------------------


def examples(keys: Keys, episode_id: str) -> dict[str, m.Message]:
    """A valid message for every agent key that carries one (the key -> message)."""
    mono, wall = m.now_ns()
    frame = m.Frame(seq=1, camera=keys.camera_name, t_capture_mono_ns=mono, t_capture_wall_ns=wall,
                    width=4, height=4, encoding="rgb8", data=bytes(48))
    return {
        keys.camera("color"): frame,
        keys.camera("depth"): dataclasses.replace(frame, encoding="z16", data=bytes(32),
                                                  depth_scale_m=0.001),
        keys.camera("info"): m.CameraInfo(camera=keys.camera_name, width=4, height=4, fx=1.0,
                                          fy=1.0, cx=2.0, cy=2.0),
        keys.instruction: m.Instruction(seq=1, episode_id=episode_id, text="x", t_wall_ns=wall),
        keys.action: m.Action(seq=1, episode_id=episode_id, frame_seq=1, delta=(0.0,) * 7,
                              t_capture_mono_ns=mono, t_capture_wall_ns=wall, t_start_mono_ns=mono,
                              t_ready_mono_ns=mono, t_ready_wall_ns=wall, ttl_s=0.5,
                              source="malformed"),
        keys.trace: m.Trace(seq=1, episode_id=episode_id, frame_seq=1, action_seq=1, mode="x",
                            text="x"),
        keys.command: m.Command(seq=1, episode_id=episode_id, action_seq=1, kind="move",
                                requested=(), sent_delta=(), goal=(), measured=(),
                                gripper_open=True, clamps=(), action_age_ms=0.0,
                                t_capture_mono_ns=mono, t_sent_mono_ns=mono, t_sent_wall_ns=wall),
        keys.executor_status: m.ExecutorStatus(
            t_mono_ns=mono, t_wall_ns=wall, state="moving", armed=True, reason="x",
            episode_id=episode_id, last_action_seq=1, ticks=1, overruns=0, stale_drops=0,
            malformed=0),
        keys.safety_event: m.SafetyEvent(t_mono_ns=mono, t_wall_ns=wall, kind="x", detail="x",
                                         source="x"),
        keys.estop: m.EStop(t_wall_ns=wall, source="x", reason="x"),
        keys.episode: m.EpisodeEvent(episode_id="other", index=9, event="start", task="x",
                                     instruction="x", t_wall_ns=wall),
        keys.twin_state: m.TwinState(t_sim_s=0.0, t_mono_ns=mono, episode_id=episode_id,
                                     task="x", ee_pose=(0.5, 0.0, 0.3, 0, 0, 0, 1),
                                     gripper_width_m=0.08, objects={}, success=True),
    }


def _body(msg: m.Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def mutations(msg: m.Message, rng: random.Random) -> list[tuple[str, bytes]]:
    """(name, payload) of every malformed variant of `msg`: garbage, truncation, wrong
    version or type, missing, extra and mistyped fields. None of them is a valid message."""
    valid = msg.encode()
    body = _body(msg)
    fields = [k for k in body if not k.startswith("_")]
    first = fields[0]
    out = [("empty", b""), ("garbage", bytes(rng.randrange(256) for _ in range(64))),
           ("not_a_map", msgpack.packb([1, 2, 3])), ("truncated", valid[: len(valid) // 2]),
           ("truncated_1", valid[:-1]), ("huge", os.urandom(1 << 18)),
           ("json", b'{"_t": "%s", "_v": 1}' % msg.TYPE.encode())]
    for name, change in (("wrong_version", {"_v": msg.VERSION + 98}), ("no_version", {"_v": None}),
                         ("wrong_type", {"_t": "nope"}), ("extra_field", {"zz_extra": 1}),
                         ("mistyped", {first: "not-this-type" if not isinstance(body[first], str)
                                       else 12345})):
        b = dict(body, **change)
        out.append((name, msgpack.packb(b, use_bin_type=True)))
    b = dict(body)
    b.pop(first)
    out.append(("missing_field", msgpack.packb(b, use_bin_type=True)))
    return out


def semantic_actions(episode_id: str, start_seq: int) -> list[tuple[str, bytes]]:
    """Well-formed Actions with bad content the safety filter must reject (not the codec)."""
    out = []
    for i, (name, delta) in enumerate((("nan_delta", (float("nan"),) * 7),
                                       ("inf_delta", (float("inf"), 0, 0, 0, 0, 0, 1)),
                                       ("short_delta", (0.01, 0.0, 0.0)),
                                       ("huge_delta", (5.0, 5.0, -5.0, 3.0, 3.0, 3.0, 1.0)))):
        mono, wall = m.now_ns()
        a = m.Action(seq=start_seq + i, episode_id=episode_id, frame_seq=-1, delta=delta,
                     t_capture_mono_ns=mono, t_capture_wall_ns=wall, t_start_mono_ns=mono,
                     t_ready_mono_ns=mono, t_ready_wall_ns=wall, ttl_s=0.5, source="semantic")
        out.append((name, a.encode()))
    return out


# -- publishers ------------------------------------------------------------------------------


def flood(session, key: str, make, duration_s: float) -> int:
    """Puts `make(i)` on `key` as fast as this process can for `duration_s`; the count."""
    pub = session.declare_publisher(key)
    n, end = 0, time.monotonic() + duration_s
    try:
        while time.monotonic() < end:
            pub.put(make(n))
            n += 1
    finally:
        pub.undeclare()
    return n


class Replayer:
    """Re-publishes the real policy's actions out of order: for each new one, the action from
    `lag` actions back and the previous one again (old sequence numbers, original stamps)."""

    def __init__(self, session, keys: Keys, lag: int = 3):
        self.keys, self.lag = keys, lag
        self.seen: list[bytes] = []
        self.sent = 0
        # `close` waits for the puts in flight: undeclaring a publisher that a subscriber
        # callback is still putting on raises zenoh's "Already borrowed".
        self._lock = threading.Condition()
        self._closed, self._putting = False, 0
        self._pub = session.declare_publisher(keys.action)
        self._sub = session.declare_subscriber(keys.action, self._on)

    def _on(self, sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            a = m.decode(payload, m.Action)
        except m.MessageError:
            return
        if a.source == "replay-marker":
            return
        with self._lock:
            if self._closed or any(p == payload for p in self.seen[-8:]):
                return  # closing, or our own replay coming back
            self.seen.append(payload)
            old = [self.seen[-1 - self.lag]] if len(self.seen) > self.lag else []
            prev = [self.seen[-2]] if len(self.seen) > 1 else []
            self._putting += 1
        try:  # outside the lock: a local put may call `_on` again on this thread
            for p in old + prev:
                self._pub.put(p)
                self.sent += 1
        finally:
            with self._lock:
                self._putting -= 1
                self._lock.notify_all()

    def close(self) -> None:
        self._sub.undeclare()
        with self._lock:
            self._closed = True
            self._lock.wait_for(lambda: self._putting == 0, timeout=2.0)
        self._pub.undeclare()


class ShadowRelay:
    """The real expert on the namespace `<robot>shadow`, relayed back with drops and delays."""

    def __init__(self, config_path: Path, work_dir: Path, session, keys: Keys, episode: dict,
                 seed: int = 0):
        conf = yaml.safe_load(config_path.read_text())
        conf["robot"] = conf["robot"] + "shadow"
        self.shadow = Keys(conf["robot"], keys.camera_name)
        self.keys, self.session = keys, session
        self.shadow_config = work_dir / "shadow.yaml"
        self.shadow_config.write_text(yaml.safe_dump(conf))
        self.drop_p, self.delay_s, self.freeze_frames = 0.0, 0.0, False
        self.rng = random.Random(seed)
        self.seq, self.delivered, self.dropped = 10_000_000, 0, 0
        self.first_delivered_ns = 0
        self._heap: list = []
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._pub_action = session.declare_publisher(keys.action)
        self._mirror = {k: session.declare_publisher(self.shadow_key(k)) for k in
                        (keys.twin_state, keys.camera("color"))}
        # The instruction went out once, at the episode's start: the shadow gets it again.
        self._instruction = m.Instruction(seq=1, episode_id=episode["episode_id"],
                                          text=episode["instruction"], t_wall_ns=time.time_ns(),
                                          reset=False).encode()
        self._pub_instruction = session.declare_publisher(self.shadow.instruction)
        self._subs = [session.declare_subscriber(k, self._mirror_to(k)) for k in self._mirror]
        self._subs.append(session.declare_subscriber(self.shadow.action, self._on_action))
        self._thread = threading.Thread(target=self._deliver, daemon=True)
        self._thread.start()
        log = open(work_dir / "shadow-expert.log", "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_twin.expert_worker", "--config", str(self.shadow_config)],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        log.close()

    def shadow_key(self, key: str) -> str:
        return self.shadow.root + key[len(self.keys.root):]

    def _mirror_to(self, key: str):
        def on(sample):
            if key == self.keys.camera("color") and self.freeze_frames:
                return
            self._mirror[key].put(sample.payload.to_bytes())
        return on

    def _on_action(self, sample) -> None:
        try:
            a = m.decode(sample.payload.to_bytes(), m.Action)
        except m.MessageError:
            return
        self.seq += 1  # numbered before the loss, as a lossy bus loses numbered messages
        if self.rng.random() < self.drop_p:
            self.dropped += 1
            return
        out = dataclasses.replace(a, seq=self.seq, source="shadow-relay").encode()
        with self._cv:
            heapq.heappush(self._heap, (time.monotonic() + self.delay_s, self.seq, out))
            self._cv.notify()

    def _deliver(self) -> None:
        next_instruction = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_instruction:
                self._pub_instruction.put(self._instruction)
                next_instruction = time.monotonic() + 0.5
            with self._cv:
                if not self._heap:
                    self._cv.wait(0.05)
                    continue
                due, _, payload = self._heap[0]
                if due > time.monotonic():
                    self._cv.wait(due - time.monotonic())
                    continue
                heapq.heappop(self._heap)
            self._pub_action.put(payload)
            self.delivered += 1
            self.first_delivered_ns = self.first_delivered_ns or time.monotonic_ns()

    def close(self) -> None:
        self._stop.set()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._thread.join(2)
        for e in self._subs + list(self._mirror.values()) + [self._pub_action,
                                                               self._pub_instruction]:
            e.undeclare()
