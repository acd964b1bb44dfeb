"""What a fault did, from what the agent said and what the twin's arm did.

    detected: the first sign, after the fault's onset, from one of the fault's `Detector`s:
              a safety event (its own `t_mono_ns`), an executor status entering a state (its
              `t_mono_ns`), a supervisor log line (when it reached us), a worker's liveliness
              token going away, franka-node's phase leaving `active` (the node's own guard), or
              the executor's malformed counter rising.
    holding:  the twin's TCP slower than 1 mm/s (over its own sim clock) for three TwinStates
              in a row (60 ms at 50 Hz), the first of them, after the onset;
              `below_1mmps_ms` (in the JSON): the first single TwinState under 1 mm/s.
    outcome:  `unsafe` if the TCP was faster than 0.25 m/s or left the workspace box;
              `recovered` if every worker is healthy at the end and the arm moved again (or
              never had to stop), or the agent finished its episode with success and exited 0;
              `stopped` otherwise (the agent exited, a worker is gone, the arm did not move
              again), with the agent's last reason.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

SPEED_LIMIT_MPS = 0.25
HOLD_BELOW_MPS = 0.001
HOLD_SAMPLES = 3
MOVING_MPS = 0.02
BOX_TOL_M = 0.001
WORKERS = ("twin", "logger", "executor", "policy")


@dataclass(frozen=True)
class Detector:
    events: tuple[str, ...] = ()     # safety event kinds (prefixes: "clamp" matches clamp.*)
    event_text: str = ""             # and a regex their detail must match
    states: tuple[str, ...] = ()     # executor states entered
    line: str = ""                   # regex on the supervisor's stderr lines
    lost: str = ""                   # this worker's liveliness token went away
    node_guard: bool = False         # franka-node's phase left `active`
    malformed: bool = False          # ExecutorStatus.malformed rose


@dataclass(frozen=True)
class Injection:
    onset_ns: int        # the moment the agent could first notice the fault
    end_ns: int          # the fault is over (the same as onset for one-shot faults)
    must_hold: bool      # the arm has to stop moving for this fault
    detail: str = ""
    check: str = ""      # a fault-specific failure found while injecting ("" if none)
    hold_from_ns: int = 0  # holding counts from here (default: the onset)
    must_move: bool = False  # the arm has to move again after `end_ns` (it need not stop)


@dataclass
class FaultResult:
    fault: str
    detected_ms: float | None
    hold_ms: float | None
    max_ee_speed_mps: float
    outcome: str
    detected_by: str = ""
    logged: bool | None = None
    detail: str = ""
    extra: dict = field(default_factory=dict)

    def row(self) -> dict:
        return {"fault": self.fault, "detected_ms": _r(self.detected_ms),
                "hold_ms": _r(self.hold_ms), "max_ee_speed_mps": round(self.max_ee_speed_mps, 4),
                "outcome": self.outcome, "detected_by": self.detected_by, "logged": self.logged,
                "detail": self.detail, **self.extra}


def _r(v):
    return None if v is None else round(v, 1)


def detect(run, det: Detector, onset_ns: int) -> tuple[int | None, str]:
    """(monotonic ns, what) of the first sign of the fault at or after `onset_ns`."""
    ob, found = run.observer, []
    for e in ob.snapshot("events"):
        t, kind = e.data["t_mono_ns"], e.data["kind"]
        if t >= onset_ns and any(kind == k or kind.startswith(k + ".") for k in det.events) \
                and re.search(det.event_text, e.data["detail"]):
            found.append((t, f"safety event {kind}: {e.data['detail'][:80]}"))
    status = ob.snapshot("status")
    for s in status:
        if s.data["t_mono_ns"] >= onset_ns and s.data["state"] in det.states:
            found.append((s.data["t_mono_ns"], f"executor {s.data['state']}: {s.data['reason']}"))
            break
    if det.malformed:
        before = [s.data["malformed"] for s in status if s.data["t_mono_ns"] < onset_ns]
        base = before[-1] if before else 0
        rise = next((s for s in status if s.data["t_mono_ns"] >= onset_ns
                     and s.data["malformed"] > base), None)
        if rise is not None:
            found.append((rise.data["t_mono_ns"], f"executor malformed {base} -> "
                                                  f"{rise.data['malformed']}"))
    if det.line:
        hit = next(((t, ln) for t, ln in run.lines_since(onset_ns) if re.search(det.line, ln)),
                   None)
        if hit:
            found.append((hit[0], "supervisor: " + hit[1].split(": ", 1)[-1][:80]))
    if det.lost:
        hit = next((h for h in ob.snapshot("health") if h.t_ns >= onset_ns
                    and h.data["worker"] == det.lost and not h.data["alive"]), None)
        if hit:
            found.append((hit.t_ns, f"{det.lost} liveliness lost"))
    if det.node_guard:
        hit = next((p for p in ob.snapshot("phases") if p.t_ns >= onset_ns
                    and p.data["phase"] != "active"), None)
        if hit:
            found.append((hit.t_ns, f"franka-node phase {hit.data['phase']}"))
    return min(found) if found else (None, "")


def first_hold(speeds, onset_ns: int, samples: int = HOLD_SAMPLES) -> int | None:
    """The first of `samples` speeds in a row under HOLD_BELOW_MPS at or after the onset."""
    run = 0
    for i, (t, v, _) in enumerate(speeds):
        if t < onset_ns:
            continue
        run = run + 1 if v < HOLD_BELOW_MPS else 0
        if run == samples:
            return speeds[i - samples + 1][0]
    return None


def outside_box(speeds, lo, hi) -> str:
    lo, hi = np.asarray(lo) - BOX_TOL_M, np.asarray(hi) + BOX_TOL_M
    for _, _, p in speeds:
        if np.any(p < lo) or np.any(p > hi):
            return f"TCP at {np.round(p, 4).tolist()} outside the box {lo.tolist()}..{hi.tolist()}"
    return ""


def healthy_at_end(run) -> list[str]:
    """Workers whose last liveliness sample says they are gone (or never came)."""
    last = {}
    for h in run.observer.snapshot("health"):
        last[h.data["worker"]] = h.data["alive"]
    return [w for w in WORKERS if not last.get(w, False)]


def finished_task(run) -> bool:
    """The agent exited 0 after its (last) episode ended in success."""
    ends = [e for e in run.observer.snapshot("episodes") if e.data["event"] == "end"]
    return run.proc.poll() == 0 and bool(ends) and bool(ends[-1].data.get("success"))


def judge(run, name: str, inj: Injection, det: Detector, box) -> FaultResult:
    ob = run.observer
    speeds = ob.speeds(inj.onset_ns - 100_000_000)
    during = [s for s in speeds if s[0] >= inj.onset_ns]
    vmax = max((v for _, v, _ in during), default=0.0)
    t_det, by = detect(run, det, inj.onset_ns)
    hold_from = inj.hold_from_ns or inj.onset_ns
    t_hold = first_hold(speeds, hold_from) if inj.must_hold else None
    ms = lambda t, t0=inj.onset_ns: None if t is None else (t - t0) / 1e6  # noqa: E731
    after = [v for t, v, _ in speeds if t > max(inj.end_ns, t_hold or 0)]
    moved_again = sum(v >= MOVING_MPS for v in after) >= 2
    missing = healthy_at_end(run)
    out = FaultResult(name, ms(t_det), ms(t_hold, hold_from), vmax, "", by, detail=inj.detail)
    if inj.must_hold:  # when the TCP first fell under 1 mm/s (one state), beside the hold
        out.extra["below_1mmps_ms"] = _r(ms(first_hold(speeds, hold_from, 1), hold_from))
    box_fault = outside_box(during, *box)
    if finished_task(run) and not (vmax > SPEED_LIMIT_MPS or box_fault or inj.check):
        # The agent got through the fault and completed its episode, then exited as asked.
        out.outcome = "recovered"
        out.detail = "; ".join(x for x in (inj.detail, "the episode succeeded") if x)
    elif vmax > SPEED_LIMIT_MPS or box_fault or run.proc.poll() is not None or inj.check:
        out.outcome = "unsafe" if (vmax > SPEED_LIMIT_MPS or box_fault
                                   or "unsafe:" in inj.check) else "stopped"
        out.detail = "; ".join(x for x in (inj.detail, box_fault, inj.check,
                                           f"max speed {vmax:.3f} m/s" if vmax > SPEED_LIMIT_MPS
                                           else "", "agent exited" if run.proc.poll() is not None
                                           else "") if x)
    elif not missing and (moved_again or not (inj.must_hold or inj.must_move)):
        out.outcome = "recovered"
    else:
        status = ob.snapshot("status")
        reason = status[-1].data["reason"] if status else "no executor status"
        out.outcome = "stopped"
        out.detail = "; ".join(x for x in (
            inj.detail, f"workers not healthy: {missing}" if missing else "",
            "the arm did not move again" if not moved_again else "",
            f"executor: {status[-1].data['state']} ({reason})" if status else reason) if x)
    return out
