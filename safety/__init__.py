"""The safety layer between the policy and the arm: pure numpy, imports nothing of ours.

`Safety` is the executor's per-tick facade (ladder, e-stop, arm monitor, motion state);
`SafetyFilter.filter` is the per-action core; `SafetyLimits` holds every number, with its source.
"""

from .facade import CommandResult, Decision, Safety
from .filter import SafetyFilter
from .ladder import ArmMonitor, SafetyLadder
from .limits import SafetyLimits
from .types import (ActionInput, ArmStateSummary, Clamp, FilterResult, MotionContext, Pose,
                    SafetyDecisionEvent)

__all__ = ["ActionInput", "ArmMonitor", "ArmStateSummary", "Clamp", "CommandResult", "Decision",
           "FilterResult", "MotionContext", "Pose", "Safety", "SafetyDecisionEvent",
           "SafetyFilter", "SafetyLadder", "SafetyLimits"]
