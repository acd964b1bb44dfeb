"""The modes, by name: an explicit registry (each entry gets a smoke test).

    ecot  ecot-5step  ecot-async  ecot-quant  fast  fast-async  fast-exact
    fast-tail  fast-async-tail  (Fast ECoT, the low-level tail decoded on the frame: tail.py)
    ecot-every-5-2  ecot-every-5-3  ecot-every-5-5  ecot-every-inf-inf  (Table 4's ablation)
"""

from __future__ import annotations

from .base import Decision, Observation, Scheduler
from .exact import FastExact
from .fast import Fast, FastAsync
from .periodic import PERIODIC
from .sequential import Ecot, EcotAsync, EcotEveryK, EcotQuant
from .tail import FastAsyncTail, FastTail

SCHEDULERS: dict[str, type[Scheduler]] = {
    "ecot": Ecot,
    "ecot-5step": EcotEveryK,
    "ecot-async": EcotAsync,
    "ecot-quant": EcotQuant,
    "fast": Fast,
    "fast-async": FastAsync,
    "fast-exact": FastExact,
    "fast-tail": FastTail,
    "fast-async-tail": FastAsyncTail,
    **PERIODIC,
}


def make_scheduler(mode: str, engine, budget=None, **opts) -> Scheduler:
    if mode not in SCHEDULERS:
        raise ValueError(f"unknown mode {mode!r}; choose one of {sorted(SCHEDULERS)}")
    return SCHEDULERS[mode](engine, budget, **opts)


__all__ = ["SCHEDULERS", "make_scheduler", "Decision", "Observation", "Scheduler"]
