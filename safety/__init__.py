"""The safety filter between the policy and the arm: pure numpy, imports nothing of ours."""

from .filter import Clamp, FilterResult, Pose, SafetyFilter
from .limits import SafetyLimits

__all__ = ["Clamp", "FilterResult", "Pose", "SafetyFilter", "SafetyLimits"]
