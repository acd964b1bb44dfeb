"""ECoT with reasoning refreshed on a period: the paper's Table 4 ablation.

High-level steps are regenerated every `high_every` control steps, low-level steps every
`low_every`, the action every step (None = only at the episode's first step). 1/1 is `ecot`,
5/1 is `ecot-5step`; the other rows of the table are the `PERIODIC` variants below.
"""

from __future__ import annotations

from .. import ecot
from .base import Ctx, Scheduler
from .sequential import run_action, run_steps


class EcotEvery(Scheduler):
    """ECoT with cached reasoning: high-level every `high_every`, low-level every `low_every`."""
    name = "ecot-every"
    high_every: int | None = 5
    low_every: int | None = 1

    def __init__(self, engine, budget=None, high_every: int | None = None,
                 low_every: int | None = None):
        super().__init__(engine, budget)
        if high_every is not None:
            self.high_every = high_every
        if low_every is not None:
            self.low_every = low_every
        self._cached: dict[str, list[int]] = {}
        self._count = 0

    def _forget(self) -> None:
        self._cached, self._count = {}, 0

    @staticmethod
    def _due(every: int | None, count: int) -> bool:
        return count == 0 if every is None else count % every == 0

    def _step(self, ctx: Ctx):
        stats: list = []
        fresh_high = not self._cached or self._due(self.high_every, self._count)
        fresh_low = not self._cached or self._due(self.low_every, self._count)
        keep = {t: c for t, c in self._cached.items()
                if (t in ecot.HIGH_LEVEL and not fresh_high)
                or (t not in ecot.HIGH_LEVEL and not fresh_low)}
        steps = run_steps(ctx, self.order, [], stats, keep)
        self._cached = dict(steps)
        self._count += 1
        return (run_action(ctx, steps, stats), steps, stats,
                {"high_level_fresh": fresh_high, "low_level_fresh": fresh_low})


def _variant(high: int | None, low: int | None) -> type[EcotEvery]:
    label = lambda k: "inf" if k is None else str(k)  # noqa: E731
    name = f"ecot-every-{label(high)}-{label(low)}"
    return type(f"EcotEvery_{label(high)}_{label(low)}", (EcotEvery,),
                {"name": name, "high_every": high, "low_every": low})


# Table 4's rows beyond ecot (1/1) and ecot-5step (5/1), by mode name.
PERIODIC: dict[str, type[EcotEvery]] = {
    cls.name: cls for cls in (_variant(5, 2), _variant(5, 3), _variant(5, 5), _variant(None, None))}
