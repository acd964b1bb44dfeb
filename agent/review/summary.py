"""`ecot-agent review FILE|DIR`: what happened in a recording, as text or JSON.

Latency stages, per action, on the host's monotonic clock (exact when the reasoner and the
executor share a host):
    capture_to_start   frame capture → reasoning start      (Action.t_start - t_capture)
    reasoning          reasoning start → action ready       (Action.t_ready - t_start)
    ready_to_sent      action ready → first command sent    (Command.t_sent - Action.t_ready)
    capture_to_sent    frame capture → first command sent   (Command.t_sent - t_capture)
Prefix-cache hit rate = Σ cache_hit_tokens / Σ tokens_processed over every trace step.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict

from ..logger.stats import percentile
from .follows import follows_move
from .reader import Scan, recordings, scan
from .twin import twin_episode

STAGES = ("capture_to_start", "reasoning", "ready_to_sent", "capture_to_sent")


def dist(values) -> dict:
    values = list(values)
    if not values:
        return {"n": 0}
    return {"n": len(values), "p50": round(percentile(values, 50), 3),
            "p95": round(percentile(values, 95), 3), "p99": round(percentile(values, 99), 3),
            "mean": round(sum(values) / len(values), 3), "max": round(max(values), 3)}


def latency_samples(actions: list[dict], commands: list[dict]) -> dict[str, list]:
    """Per stage, [(t_capture_mono_ns, ms)] for each action (and its first move command)."""
    out = {s: [] for s in STAGES}
    by_seq = {}
    for a in actions:
        by_seq[a["seq"]] = a
        out["capture_to_start"].append((a["t_capture_mono_ns"],
                                        (a["t_start_mono_ns"] - a["t_capture_mono_ns"]) * 1e-6))
        out["reasoning"].append((a["t_capture_mono_ns"],
                                 (a["t_ready_mono_ns"] - a["t_start_mono_ns"]) * 1e-6))
    seen = set()
    for c in commands:
        a = by_seq.get(c.get("action_seq"))
        if a is None or c["action_seq"] in seen or c.get("kind") != "move":
            continue
        seen.add(c["action_seq"])
        out["ready_to_sent"].append((a["t_capture_mono_ns"],
                                     (c["t_sent_mono_ns"] - a["t_ready_mono_ns"]) * 1e-6))
        out["capture_to_sent"].append((a["t_capture_mono_ns"],
                                       (c["t_sent_mono_ns"] - c["t_capture_mono_ns"]) * 1e-6))
    return out


def _episodes(scans: list[Scan]) -> dict[str, list[Scan]]:
    groups: dict[str, list[Scan]] = defaultdict(list)
    for s in scans:
        groups[s.meta("episode").get("episode_id") or s.path.stem].append(s)
    return groups


def _episode_row(eid: str, parts: list[Scan]) -> dict:
    parts = sorted(parts, key=lambda s: int(s.meta("episode").get("part", 1) or 1))
    first, last = parts[0].meta("episode"), parts[-1]
    outcome = last.meta("outcome")
    if outcome.get("event") == "end":
        result = "success" if outcome.get("success") == "True" else "failure"
    elif outcome.get("event") in ("interrupted", "none"):
        result = "interrupted"
    elif not last.complete:
        result = "incomplete (file cut short: run `ecot-agent review recover`)"
    else:
        result = outcome.get("event", "unknown")
    span_s = (max(s.last_ns for s in parts) - min(s.first_ns for s in parts)) * 1e-9
    duration = float(outcome.get("duration_s") or 0) or span_s
    return {"episode_id": eid, "outcome": result, "success": result == "success",
            "duration_s": round(duration, 3), "recorded_s": round(span_s, 3),
            "reason": outcome.get("end_reason") or outcome.get("reason", ""),
            "instruction": first.get("instruction", ""), "task": first.get("task", ""),
            "mode": first.get("policy_mode", ""), "model": first.get("model", ""),
            "files": [str(s.path) for s in parts]}


def _drops(s: Scan) -> tuple[dict, dict]:
    meta = s.meta("logger")
    if meta:
        return json.loads(meta.get("drops", "{}")), json.loads(meta.get("malformed", "{}"))
    stats = s.of("/logger/stats")  # a file that never closed: its last stats message
    return (stats[-1][1].get("drops", {}) if stats else {}), {}


def _reasoning(traces: list[dict], actions: list[dict]) -> dict:
    modes = Counter(t.get("mode", "") for t in traces)
    generated, processed, hits, per_tag = [], 0, 0, defaultdict(list)
    for t in traces:
        steps = t.get("steps") or []
        generated.append(sum(int(s.get("tokens_generated", 0)) for s in steps))
        processed += sum(int(s.get("tokens_processed", 0)) for s in steps)
        hits += sum(int(s.get("cache_hit_tokens", 0)) for s in steps)
        for s in steps:
            per_tag[s.get("tag", "?")].append(float(s.get("ms", 0.0)))
    return {"traces": len(traces), "modes": dict(modes),
            "tokens_per_step": dist(generated),
            "prefix_cache_hit_rate": round(hits / processed, 4) if processed else None,
            "ms_per_tag": {k: round(sum(v) / len(v), 3) for k, v in per_tag.items()},
            "follows_move": follows_move(traces, actions)}


def summarize(target) -> dict:
    """The summary of a file or of every recording under a directory."""
    return summarize_scans([scan(p) for p in recordings(target)])


def summarize_scans(scans: list[Scan]) -> dict:
    topics, drops, malformed = Counter(), Counter(), Counter()
    safety, clamps, lat = Counter(), Counter(), {k: [] for k in STAGES}
    traces, episodes, all_actions = [], [], []
    for eid, parts in sorted(_episodes(scans).items()):
        row = _episode_row(eid, parts)
        twin = twin_episode([o for s in parts for _, o in s.of("/twin/state")])
        episodes.append(dict(row, twin=twin) if twin is not None else row)
        actions = [o for s in parts for _, o in s.of("/policy/action")]
        commands = [o for s in parts for _, o in s.of("/executor/command")]
        all_actions += actions
        for stage, xs in latency_samples(actions, commands).items():
            lat[stage] += [ms for _, ms in xs]
        for s in parts:
            topics.update(s.counts)
            d, bad = _drops(s)
            drops.update(d)
            malformed.update(bad)
            traces += [o for _, o in s.of("/policy/trace")]
            safety.update(o.get("kind", "?") for _, o in s.of("/safety/event"))
            safety["estop"] += len(s.of("/safety/estop"))
            clamps.update(c.get("check", "?") for _, o in s.of("/executor/command")
                          for c in o.get("clamps") or [])
    safety = Counter({k: v for k, v in safety.items() if v})
    return {
        "files": [{"path": str(s.path), "complete": s.complete, "indexed": s.indexed,
                   "messages": sum(s.counts.values()), "error": s.error} for s in scans],
        "episodes": episodes,
        "topics": dict(sorted(topics.items())),
        "messages": sum(topics.values()),
        "drops": dict(drops), "dropped_total": sum(drops.values()),
        "malformed": dict(malformed),
        "latency_ms": {k: dist(v) for k, v in lat.items()},
        "reasoning": _reasoning(traces, all_actions),
        "safety_events": dict(safety),
        "clamps": dict(clamps),
    }


def _fmt(d: dict) -> str:
    if not d.get("n"):
        return "no samples"
    return (f"p50 {d['p50']:8.1f}  p95 {d['p95']:8.1f}  p99 {d['p99']:8.1f}  "
            f"max {d['max']:8.1f}  (n={d['n']})")


def render(s: dict) -> str:
    lines = []
    for f in s["files"]:
        state = "ok" if f["indexed"] else ("no index" if f["complete"] else
                                           f"CUT SHORT ({f['error']})")
        lines.append(f"file {f['path']}: {f['messages']} messages, {state}")
    lines.append("")
    for e in s["episodes"]:
        lines.append(f"episode {e['episode_id']}: {e['outcome']}, {e['duration_s']:.1f} s"
                     f"{' (' + e['reason'] + ')' if e['reason'] else ''}; mode {e['mode'] or '?'}"
                     f", \"{e['instruction']}\"")
        if "twin" in e:
            t, low = e["twin"], e["twin"]["low_far_z_m"]
            lines.append(f"  twin: {t['object']} {'lifted' if t['lifted'] else 'never lifted'}"
                         f"; lowest TCP while beside it "
                         f"{'-' if low is None else '%.3f m' % low}; other objects pushed up "
                         f"to {t['others_pushed_m']:.3f} m")
    lines += ["", f"messages per topic ({s['messages']} in all):"]
    width = max((len(t) for t in s["topics"]), default=10)
    lines += [f"  {t:<{width}}  {n:8d}" for t, n in s["topics"].items()]
    lines.append(f"dropped by the logger: {s['dropped_total']}"
                 + (f" {s['drops']}" if s["drops"] else "")
                 + (f"; malformed: {s['malformed']}" if s["malformed"] else ""))
    lines += ["", "latency per stage (ms):"]
    lines += [f"  {k:<17} {_fmt(v)}" for k, v in s["latency_ms"].items()]
    r = s["reasoning"]
    tps = r["tokens_per_step"]
    hit = r["prefix_cache_hit_rate"]
    lines += ["", f"reasoning: {r['traces']} traces, modes {r['modes'] or '-'}; tokens per step "
                  f"{'p50 %.0f, mean %.1f' % (tps['p50'], tps['mean']) if tps.get('n') else '-'};"
                  f" prefix-cache hit rate {'%.1f %%' % (100 * hit) if hit is not None else '-'}"]
    fm = r["follows_move"]
    lines.append("action follows its MOVE: " + (
        f"{fm['followed']} of the {fm['steps']} steps whose MOVE names a motion "
        f"({100 * fm['rate']:.0f} %)" if fm["steps"] else "no step's MOVE names a motion"))
    lines.append("safety events: " + (", ".join(f"{k} {v}" for k, v in
                                                sorted(s["safety_events"].items())) or "none")
                 + ("; clamps: " + ", ".join(f"{k} {v}" for k, v in s["clamps"].items())
                    if s["clamps"] else ""))
    return "\n".join(lines)
