"""`ecot-agent review compare A B`: two recordings (or directories) side by side."""

from __future__ import annotations

from .summary import STAGES


def _row(name, a, b, fmt="{:.1f}") -> tuple[str, str, str, str]:
    def f(x):
        return "-" if x is None else fmt.format(x)
    delta = "" if a is None or b is None else (fmt.format(b - a) if b - a < 0 else
                                                "+" + fmt.format(b - a))
    return name, f(a), f(b), delta


def compare(a: dict, b: dict) -> list[tuple[str, str, str, str]]:
    """Rows (metric, A, B, B − A) from two summaries."""
    def ep(s, key):
        eps = s["episodes"]
        return sum(e[key] for e in eps) / len(eps) if eps else None
    rows = [_row("episodes", len(a["episodes"]), len(b["episodes"]), "{:d}"),
            _row("success rate", ep(a, "success"), ep(b, "success"), "{:.2f}"),
            _row("duration s (mean)", ep(a, "duration_s"), ep(b, "duration_s")),
            _row("messages", a["messages"], b["messages"], "{:d}"),
            _row("dropped", a["dropped_total"], b["dropped_total"], "{:d}")]
    for stage in STAGES:
        for q in ("p50", "p95", "p99"):
            rows.append(_row(f"{stage} {q} ms", a["latency_ms"][stage].get(q),
                             b["latency_ms"][stage].get(q)))
    ra, rb = a["reasoning"], b["reasoning"]
    rows.append(_row("tokens per step p50", ra["tokens_per_step"].get("p50"),
                     rb["tokens_per_step"].get("p50")))
    rows.append(_row("prefix-cache hit rate", ra["prefix_cache_hit_rate"],
                     rb["prefix_cache_hit_rate"], "{:.3f}"))
    rows.append(("reasoning modes", str(ra["modes"]), str(rb["modes"]), ""))
    for kind in sorted(set(a["safety_events"]) | set(b["safety_events"])):
        rows.append(_row(f"safety {kind}", a["safety_events"].get(kind, 0),
                         b["safety_events"].get(kind, 0), "{:d}"))
    return rows


def render(rows, name_a: str, name_b: str) -> str:
    w = [max(len(r[i]) for r in rows + [("metric", name_a, name_b, "B - A")]) for i in range(4)]
    head = ("metric", name_a, name_b, "B - A")
    lines = ["  ".join(h.ljust(w[i]) if i == 0 else h.rjust(w[i]) for i, h in enumerate(head))]
    lines += ["  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r))
              for r in rows]
    return "\n".join(lines)
