"""`SafetyLimits`: the numbers the filter enforces, each with its source."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SafetyLimits:
    # Per policy step, against the measured pose. 0.05 m is deoxys' cap and 250 mm/s (ISO 10218-1
    # reduced speed) at a 5 Hz policy; DROID uses 0.075 m at 15 Hz.
    max_step_translation_m: float = 0.05
    # Per policy step. DROID's 0.15 rad.
    max_step_rotation_rad: float = 0.15
    # The TCP box in the base frame (m). The defaults fit a tabletop in front of a Panda; the
    # real cell's config must set its own. Polymetis keeps 0.05 m from its limits.
    workspace_min_m: tuple[float, float, float] = (0.25, -0.40, 0.005)
    workspace_max_m: tuple[float, float, float] = (0.80, 0.40, 0.60)
    # Gripper action in [0, 1], 1 open (Bridge convention): open above this.
    gripper_open_threshold: float = 0.5

    def __post_init__(self):
        for name in ("max_step_translation_m", "max_step_rotation_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if self.max_step_translation_m > 0.075:
            raise ValueError(f"max_step_translation_m {self.max_step_translation_m} is above 0.075 m "
                             "(DROID's per-step cap); lower it")
        if self.max_step_rotation_rad > 0.3:
            raise ValueError(f"max_step_rotation_rad {self.max_step_rotation_rad} is above 0.3 rad; "
                             "lower it")
        for lo, hi, axis in zip(self.workspace_min_m, self.workspace_max_m, "xyz"):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"workspace_min_m/workspace_max_m: the {axis} range "
                                 f"[{lo}, {hi}] is empty or not finite")
        if not 0.0 < self.gripper_open_threshold < 1.0:
            raise ValueError("gripper_open_threshold must be strictly between 0 and 1")
