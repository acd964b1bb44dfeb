"""Counters of the logger: per topic written, per key malformed and dropped, messages outside
an episode, and the write latency (arrival → written to the file)."""

from __future__ import annotations

import array
from dataclasses import dataclass, field


def percentile(values, q: float) -> float:
    """The q-th percentile (0..100) by linear interpolation; nan for no values."""
    xs = sorted(values)
    if not xs:
        return float("nan")
    pos = (len(xs) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


@dataclass
class Counters:
    written: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    outside_episode: int = 0
    unrouted: int = 0
    write_ms: array.array = field(default_factory=lambda: array.array("d"))
    MAX_SAMPLES = 200_000

    def wrote(self, topic: str, latency_ms: float) -> None:
        self.written[topic] = self.written.get(topic, 0) + 1
        if len(self.write_ms) < self.MAX_SAMPLES:
            self.write_ms.append(latency_ms)

    def bad(self, key: str) -> int:
        self.malformed[key] = self.malformed.get(key, 0) + 1
        return self.malformed[key]

    def latency(self) -> dict[str, float]:
        w = self.write_ms
        return {"write_ms_p50": percentile(w, 50), "write_ms_p99": percentile(w, 99),
                "write_ms_max": max(w) if w else float("nan")}
