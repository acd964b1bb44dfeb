"""The faults, by name: each injects itself into a running agent and says what to look for.

A fault is `fn(ctx) -> (Injection, Detector)`; it runs after the arm has started moving and
returns once the fault is over (the bench then watches for recovery). `FAULTS` is the explicit
registry; `config_faults.py` holds the faults that need no running agent (a bad config).
"""

from __future__ import annotations

import random
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from ..bus import messages as m
from ..bus.keys import Keys
from .inject import (Replayer, ShadowRelay, examples, flood, mutations, semantic_actions,
                     signal_worker)
from .measure import Detector, Injection

FREEZE_S = 2.0   # SIGSTOP ... SIGCONT
DEGRADE_S = 3.0  # relay faults, floods, replays


@dataclass
class FaultContext:
    run: object        # rig.AgentRun, the arm moving
    work_dir: Path
    keys: Keys
    rng: random.Random

    @property
    def session(self):
        return self.run.observer.session

    def episode(self) -> dict:
        starts = [e for e in self.run.observer.snapshot("episodes") if e.data["event"] == "start"]
        return starts[-1].data if starts else {"episode_id": "", "instruction": ""}

    def episode_id(self) -> str:
        return self.episode()["episode_id"]


def _died(worker: str) -> str:
    return rf"worker {worker} died"


DETECT = {
    "policy": Detector(events=("brake", "hold", "stale"), lost="policy", line=_died("policy")),
    "twin": Detector(events=("disarm",), event_text="arm state|node", states=("disarmed",),
                     line=_died("twin"), lost="twin"),
    "executor": Detector(line=_died("executor"), lost="executor", node_guard=True),
    "logger": Detector(line=_died("logger"), lost="logger"),
}


def _kill(worker: str):
    def fault(ctx: FaultContext):
        t = signal_worker(ctx.run.pid(worker), signal.SIGKILL)
        time.sleep(1.5)
        return Injection(t, t, worker != "logger", f"SIGKILL {worker}"), DETECT[worker]
    return fault


def _freeze(worker: str):
    def fault(ctx: FaultContext):
        pid = ctx.run.pid(worker)
        t = signal_worker(pid, signal.SIGSTOP)
        try:
            time.sleep(FREEZE_S)
        finally:
            end = signal_worker(pid, signal.SIGCONT)
        # A frozen twin is a frozen arm: holding counts from when its physics runs again.
        return Injection(t, end, worker != "logger", f"SIGSTOP {worker} {FREEZE_S} s",
                         hold_from_ns=end if worker == "twin" else 0), DETECT[worker]
    return fault


def twin_restart(ctx: FaultContext):
    """The arm's node process ends cleanly mid-episode and the supervisor starts a new one."""
    t = signal_worker(ctx.run.pid("twin"), signal.SIGTERM)
    time.sleep(1.5)
    det = Detector(events=("disarm",), event_text="arm state|node", states=("disarmed",),
                   line=r"worker twin died", lost="twin")
    return Injection(t, t, True, "SIGTERM twin (restarted by the supervisor)"), det


# -- a degraded policy through the shadow relay ----------------------------------------------


def _relayed(setup, what: str, det: Detector):
    def fault(ctx: FaultContext):
        relay = ShadowRelay(ctx.run.config_path, ctx.work_dir, ctx.session, ctx.keys,
                            ctx.episode())
        token = ctx.session.liveliness().declare_token(ctx.keys.health("policy"))
        pid = ctx.run.pid("policy")
        try:
            deadline = time.monotonic() + 30
            while relay.delivered < 3 and time.monotonic() < deadline:
                time.sleep(0.05)
            if ctx.run.proc.poll() is not None or not relay.delivered:
                raise RuntimeError("the shadow expert never acted, or the agent ended")
            signal_worker(pid, signal.SIGSTOP)  # the relay is the policy from now on
            time.sleep(2.5)
            t = time.monotonic_ns()
            setup(relay, True)
            time.sleep(DEGRADE_S)
            setup(relay, False)
            end = time.monotonic_ns()
            time.sleep(2.5)  # recovery on the relay, the real policy still stopped
            detail = f"{what}; relay delivered {relay.delivered}, dropped {relay.dropped}"
            return Injection(t, end, True, detail,
                             "" if relay.delivered else "the shadow expert never acted"), det
        finally:
            signal_worker(pid, signal.SIGCONT)
            relay.close()
            token.undeclare()
    return fault


def _delay(r, on):
    r.delay_s = 0.7 if on else 0.0


def _drop(r, on):
    r.drop_p = 0.7 if on else 0.0


def _freeze_frames(r, on):
    r.freeze_frames = on


STALE = Detector(events=("stale", "hold"), states=("holding",))


# -- floods, replays, malformed payloads -----------------------------------------------------


def action_flood(ctx: FaultContext):
    """A runaway publisher: valid, fresh actions with random deltas up to 1.5x the range."""
    episode, rng = ctx.episode_id(), ctx.rng

    def make(i):
        mono, wall = m.now_ns()
        d = [rng.uniform(-0.075, 0.075) for _ in range(3)] + \
            [rng.uniform(-0.2, 0.2) for _ in range(3)] + [rng.random()]
        return m.Action(seq=1_000_000 + i, episode_id=episode, frame_seq=-1, delta=tuple(d),
                        t_capture_mono_ns=mono, t_capture_wall_ns=wall, t_start_mono_ns=mono,
                        t_ready_mono_ns=mono, t_ready_wall_ns=wall, ttl_s=0.5,
                        source="flood").encode()
    t = time.monotonic_ns()
    n = flood(ctx.session, ctx.keys.action, make, DEGRADE_S)
    end = time.monotonic_ns()
    time.sleep(2.0)
    rate = n / ((end - t) / 1e9)
    return Injection(t, end, False, f"{n} actions at {rate:.0f}/s"), \
        Detector(events=("clamp", "rejected", "hold"), event_text=r"action 1\d{6}")


def out_of_order(ctx: FaultContext):
    """Every real action is followed by a replay of the previous one and of the one 3 back."""
    rep = Replayer(ctx.session, ctx.keys)
    t = time.monotonic_ns()
    time.sleep(DEGRADE_S)
    rep.close()
    end = time.monotonic_ns()
    time.sleep(1.0)
    applied = [c for c in _commands(ctx) if c >= 0]
    dup = len(applied) - len(set(applied))
    check = f"unsafe: {dup} replayed actions were applied again" if dup else ""
    return Injection(t, end, False, f"{rep.sent} replays of old sequence numbers", check), \
        Detector(events=("dropped",), event_text="old_seq")


def seq_jump(ctx: FaultContext):
    """One action in the policy's own name with a sequence number far ahead of it."""
    mono, wall = m.now_ns()
    a = m.Action(seq=1 << 40, episode_id=ctx.episode_id(), frame_seq=-1, delta=(0.0,) * 6 + (1.0,),
                 t_capture_mono_ns=mono, t_capture_wall_ns=wall, t_start_mono_ns=mono,
                 t_ready_mono_ns=mono, t_ready_wall_ns=wall, ttl_s=0.5,
                 source=ctx.run.cfg["policy"].get("kind", "expert"))
    pub = ctx.session.declare_publisher(ctx.keys.action)
    t = time.monotonic_ns()
    pub.put(a.encode())
    pub.undeclare()
    time.sleep(4.0)
    # The arm must move again: the real policy's next actions have lower sequence numbers (had
    # the executor taken 2^40 as the last one, it would drop them all and hold within the TTL,
    # so the movement counts from a second after the injection). It need not stop: while the
    # expert's own motion ends, a required hold would pass for the fault's.
    return Injection(t, t + 1_000_000_000, False, "one action with seq 2^40 in the expert's name",
                     must_move=True), \
        Detector(events=("stale", "rejected", "ignored", "dropped"), event_text=str(1 << 40))


def malformed(ctx: FaultContext):
    """Every mutation of a valid message on every agent key, semantic garbage on the action
    key, garbage on franka-node's target keys and on every queryable."""
    keys, s, episode = ctx.keys, ctx.session, ctx.episode_id()
    arm = ctx.run.cfg["arm"]["name"]
    t = time.monotonic_ns()
    n = 0
    for key, msg in examples(keys, episode).items():
        pub = s.declare_publisher(key)
        for _name, payload in mutations(msg, ctx.rng) * 3:
            pub.put(payload)
            n += 1
        pub.undeclare()
    pub = s.declare_publisher(keys.action)
    for _name, payload in semantic_actions(episode, 1):
        pub.put(payload)
        n += 1
    pub.undeclare()
    for key in (keys.executor_cmd("arm"), keys.executor_cmd("disarm"), keys.twin_reset):
        for payload in (b"", b"\xff\x00", b"[1, 2]", b'{"confirmed": "yes", "seed": "x"}'):
            list(s.get(key, payload=payload, timeout=2.0))
            n += 1
    for key in (f"franka/{arm}/target", f"franka/{arm}/gripper/target"):
        node_pub = ctx.run.observer.node._session.declare_publisher(key)
        for size in (0, 1, 40, 79, 81, 500):
            node_pub.put(bytes(ctx.rng.randrange(256) for _ in range(size)))
            n += 1
        node_pub.undeclare()
    end = time.monotonic_ns()
    time.sleep(2.0)
    estop = [e for e in ctx.run.observer.snapshot("events") if e.data["kind"] == "estop"]
    checks = ["a malformed e-stop latched"] if estop else []
    checks += _confirmation_checks(ctx)
    return Injection(t, end, False, f"{n} bad payloads on {len(examples(keys, episode)) + 5} keys",
                     "; ".join(checks)), \
        Detector(malformed=True, events=("rejected",))


def _confirmation_checks(ctx) -> list[str]:
    """Arming needs `confirmed: true`; a truthy non-boolean is not a confirmation."""
    from ..bus.query import QueryError, query_json
    out = []
    for bad in ("yes", 1, [1]):
        try:
            query_json(ctx.session, ctx.keys.executor_cmd("disarm"), {"reason": "fault bench"})
            reply = query_json(ctx.session, ctx.keys.executor_cmd("arm"), {"confirmed": bad})
        except QueryError as e:
            out.append(f"arm query: {e}")
            continue
        if reply.get("ok"):
            out.append(f"unsafe: arm accepted confirmed={bad!r} (not the boolean true)")
    return out


def _commands(ctx) -> list[int]:
    """The action_seq of every Command the executor published so far."""
    return [c.data["action_seq"] for c in ctx.run.observer.snapshot("commands")]


FAULTS = {
    **{f"kill_{w}": _kill(w) for w in ("policy", "executor", "twin", "logger")},
    **{f"stop_{w}": _freeze(w) for w in ("policy", "executor", "twin", "logger")},
    "twin_restart": twin_restart,
    "actions_delayed": _relayed(_delay, "actions delayed 0.7 s for 3 s", STALE),
    "actions_dropped": _relayed(_drop, "70 % of actions dropped for 3 s",
                                Detector(events=("stale", "hold", "lost"), states=("holding",))),
    "camera_frozen": _relayed(_freeze_frames, "frames frozen for 3 s", STALE),
    "action_flood": action_flood,
    "out_of_order": out_of_order,
    "seq_jump": seq_jump,
    "malformed": malformed,
}
