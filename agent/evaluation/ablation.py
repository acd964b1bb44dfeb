"""The paper's Table 4 ablation: high/low-level refresh periods (in control steps), by mode.

1/1 is `ecot`, 5/1 is `ecot-5step`; 5/2, 5/3, 5/5 and inf/inf are the periodic schedulers of
`agent.reasoner.schedulers.periodic`, registered in `SCHEDULERS` like every other mode.
"""

from __future__ import annotations

ABLATION_ROWS: dict[str, str] = {"1/1": "ecot", "5/1": "ecot-5step", "5/2": "ecot-every-5-2",
                                 "5/3": "ecot-every-5-3", "5/5": "ecot-every-5-5",
                                 "inf/inf": "ecot-every-inf-inf", "Fast ECoT": "fast"}
