"""`SafetyLimits`: the numbers the safety layer enforces, each with its source beside it.

Every limit is checked in `__post_init__`; an out-of-range value is a `ValueError` that names the
field and says what to do (the config loader turns it into a `ConfigError` under `safety.`).
A limit is never silently widened or accepted: a looser cell needs an explicit, reviewed change.

Sources are the robot facts in `shared/FACTS.md` (Franka documentation, libfranka, polymetis,
DROID, deoxys) unless a comment says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# -- the Panda's own limits (FACTS.md, Franka documentation); no SafetyLimits may exceed them --
PANDA_MAX_SPEED_MPS = 1.7
PANDA_MAX_ACCEL_MPS2 = 13.0
PANDA_MAX_ANGULAR_SPEED_RADPS = 2.5
PANDA_MAX_ANGULAR_ACCEL_RADPS2 = 25.0
PANDA_REACH_M = 0.855
# Per-step caps of the most permissive common 7-DoF delta setup (DROID at 15 Hz).
DROID_MAX_STEP_TRANSLATION_M = 0.075
DROID_MAX_STEP_ROTATION_RAD = 0.15
# ISO 10218-1 reduced speed of the TCP.
ISO_REDUCED_SPEED_MPS = 0.25
# ISO's reduced speed at a 0.25 m lever arm (a point of a held tool 0.25 m from the TCP).
REDUCED_ANGULAR_SPEED_RADPS = 1.0
# franka-node stops on its own after 2 s of silence and holds after 0.2 s; ours must act first.
FRANKA_NODE_STOP_S = 2.0
FRANKA_NODE_HOLD_S = 0.2
# franka-node's stop blocks for the library's settle, at most 5 s, while its state pauses.
FRANKA_NODE_SETTLE_MAX_S = 5.0


@dataclass(frozen=True)
class SafetyLimits:
    # -- per policy step, applied against the MEASURED pose --------------------------------------
    # 0.05 m: deoxys' cap, and ISO's 0.25 m/s reduced speed over one 5 Hz (Bridge) step.
    # At most DROID's 0.075 m.
    max_step_translation_m: float = 0.05
    # 0.15 rad: DROID's cap; 0.75 rad/s at 5 Hz. At most DROID's 0.15 rad.
    max_step_rotation_rad: float = 0.15
    # Validation: the normalised range of an action is, per axis, +-max_step_translation_m for
    # dx, dy, dz, +-max_step_rotation_rad for the rotation vector, [0, 1] for the gripper. Values
    # inside are kept, values up to this factor times the half-range beyond the range's centre are
    # clipped, and an action with any value further out is rejected as a hallucination
    # (e.g. dx > 0.075 m at the default cap). 1.5 per the issue; within [1, 2].
    reject_factor: float = 1.5

    # -- workspace ---------------------------------------------------------------------------
    # The TCP box in the base frame (m). The defaults fit a tabletop in front of a Panda; the
    # real cell's config must set its own.
    workspace_min_m: tuple[float, float, float] = (0.25, -0.40, 0.005)
    workspace_max_m: tuple[float, float, float] = (0.80, 0.40, 0.60)
    # Inside this distance from a wall, the step toward that wall is capped at
    # max_step * (distance / margin)^2: full at the margin, zero at the wall (never crossed).
    # 0.05 m: polymetis' workspace margin.
    workspace_margin_m: float = 0.05
    # The reach sphere: the TCP stays within reach_m - reach_margin_m of the shoulder.
    # The shoulder (joint 2 axis) is 0.333 m above the base (Panda DH d1; Franka documentation).
    reach_center_m: tuple[float, float, float] = (0.0, 0.0, 0.333)
    # 0.855 m: the Panda's reach. At most 0.855 m.
    reach_m: float = PANDA_REACH_M
    # 0.05 m: polymetis' margin, so the arm never stretches into its singular, fully extended pose.
    reach_margin_m: float = 0.05

    # -- speed and acceleration of the commanded TCP motion ----------------------------------
    # 0.25 m/s: ISO 10218-1 reduced speed (people share the cell). Above it only with
    # allow_above_reduced_speed, and never above the Panda's 1.7 m/s.
    max_speed_mps: float = ISO_REDUCED_SPEED_MPS
    # 0.75 rad/s: DROID's 0.15 rad step at 5 Hz, 30 % of the Panda's 2.5 rad/s; a point 0.25 m
    # from the TCP then moves at 0.19 m/s, under ISO's reduced speed. Above 1.0 rad/s only with
    # allow_above_reduced_speed, never above 2.5 rad/s.
    max_angular_speed_radps: float = 0.75
    # 1.25 m/s^2: from rest to 0.25 m/s in one 5 Hz (Bridge) step and no faster; 10 % of the
    # Panda's 13 m/s^2. At most half the Panda's limit.
    max_accel_mps2: float = 1.25
    # 3.75 rad/s^2: from rest to 0.75 rad/s in one 5 Hz step; 15 % of the Panda's 25 rad/s^2.
    # At most half the Panda's limit.
    max_angular_accel_radps2: float = 3.75
    # Permit max_speed_mps above 0.25 m/s / max_angular_speed_radps above 1.0 rad/s: only for a
    # fenced cell with nobody inside (a risk assessment, not a tuning knob).
    allow_above_reduced_speed: bool = False

    # -- gripper -----------------------------------------------------------------------------
    # Gripper action in [0, 1], 1 open (Bridge convention). With no earlier command: open above
    # this. Then hysteresis: an open gripper closes below threshold - hysteresis, a closed one
    # opens above threshold + hysteresis (0.4 / 0.6: OpenVLA's gripper outputs hover near 0.5
    # while it hesitates; a band keeps that from chattering).
    gripper_open_threshold: float = 0.5
    gripper_hysteresis: float = 0.1
    # At most one open/close toggle per this many seconds. 1 s: about one full stroke of the
    # Franka Hand; faster toggling drops objects (engineering choice, not in FACTS.md).
    gripper_min_toggle_interval_s: float = 1.0

    # -- the stale-action ladder (driven by time) --------------------------------------------
    # An action older than this (or than its own ttl_s, whichever is smaller) is never applied:
    # decelerate and hold. 0.5 s: the policy config's default TTL, 2.5 Bridge periods. Must be
    # below stop_after_s.
    max_action_ttl_s: float = 0.5
    # No valid action for this long (since the last one applied, or since the arm's session
    # started after arming): stop and disarm. 1 s: deoxys' and polymetis' silence-to-stop; at
    # most franka-node's own 2 s.
    stop_after_s: float = 1.0
    # A measured state older than this is not a pose to move from: stop and disarm.
    # 0.1 s: half franka-node's 0.2 s silence-to-hold.
    max_state_age_s: float = 0.1
    # While the node stops a session (brake, end of session) its state pauses for the library's
    # settle, "about 0.3 s, at most 5 s" (franka-node README): a state this old is still the
    # arm's, and nothing moves until the stop is over. Longer: the node is gone, stop and disarm.
    max_stop_settle_s: float = 5.5

    # -- arm state ---------------------------------------------------------------------------
    # control_command_success_rate (libfranka: the share of the last 100 1 kHz commands that
    # arrived), checked while the node's phase is `active`. Below warn: a warning event; below
    # warn for success_rate_stop_after_s: stop and disarm. Below stop: at once (20 consecutive
    # lost packets stop the robot by itself, so 0.80 is the last sample before its reflex).
    success_rate_warn_below: float = 0.95
    success_rate_stop_below: float = 0.80
    # 0.5 s: 25 ticks at the executor's 50 Hz.
    success_rate_stop_after_s: float = 0.5

    def __post_init__(self):
        _positive(self, "max_step_translation_m", DROID_MAX_STEP_TRANSLATION_M,
                  "DROID's per-step cap, the most permissive in common use")
        _positive(self, "max_step_rotation_rad", DROID_MAX_STEP_ROTATION_RAD,
                  "DROID's per-step cap, the most permissive in common use")
        _within(self, "reject_factor", 1.0, 2.0)
        self._check_workspace()
        self._check_motion()
        self._check_gripper()
        self._check_ladder()
        _within(self, "success_rate_stop_below", 0.5, 1.0)
        _within(self, "success_rate_warn_below", self.success_rate_stop_below, 1.0,
                "must be at least success_rate_stop_below and at most 1")
        _positive(self, "success_rate_stop_after_s", FRANKA_NODE_STOP_S, "franka-node's own stop")

    def _check_workspace(self):
        for name in ("workspace_min_m", "workspace_max_m", "reach_center_m"):
            value = getattr(self, name)
            if len(value) != 3 or not all(_finite(v) for v in value):
                raise ValueError(f"{name} must be three finite numbers (x, y, z in m), got {value}")
        for lo, hi, axis in zip(self.workspace_min_m, self.workspace_max_m, "xyz"):
            if not lo < hi:
                raise ValueError(f"workspace_min_m/workspace_max_m: the {axis} range [{lo}, {hi}] "
                                 "is empty; set workspace_min_m below workspace_max_m on every axis")
            if max(abs(lo), abs(hi)) > 1.5 * PANDA_REACH_M:
                raise ValueError(f"workspace_min_m/workspace_max_m: the {axis} range [{lo}, {hi}] "
                                 "reaches beyond 1.28 m, far outside the Panda's 0.855 m reach; "
                                 "a box this size is a typo, measure the cell")
        narrowest = min(h - lo for lo, h in zip(self.workspace_min_m, self.workspace_max_m))
        _positive(self, "workspace_margin_m", narrowest / 2,
                  "half the narrowest side of the workspace box")
        _positive(self, "reach_m", PANDA_REACH_M, "the Panda's reach")
        _positive(self, "reach_margin_m", self.reach_m / 2, "half of reach_m")
        closest = [min(max(c, lo), hi) for c, lo, hi in
                   zip(self.reach_center_m, self.workspace_min_m, self.workspace_max_m)]
        gap = math.dist(closest, self.reach_center_m)
        if gap >= self.reach_m - self.reach_margin_m:
            raise ValueError(f"the workspace box is {gap:.3f} m from reach_center_m, beyond "
                             f"reach_m - reach_margin_m = {self.reach_m - self.reach_margin_m} m: "
                             "no pose in it can be reached; move the box toward the robot")

    def _check_motion(self):
        speed_cap = PANDA_MAX_SPEED_MPS if self.allow_above_reduced_speed else ISO_REDUCED_SPEED_MPS
        _positive(self, "max_speed_mps", speed_cap,
                  "the Panda's limit" if self.allow_above_reduced_speed else
                  "ISO 10218-1 reduced speed; above it only with allow_above_reduced_speed: true "
                  "in a fenced cell")
        ang_cap = (PANDA_MAX_ANGULAR_SPEED_RADPS if self.allow_above_reduced_speed
                   else REDUCED_ANGULAR_SPEED_RADPS)
        _positive(self, "max_angular_speed_radps", ang_cap,
                  "the Panda's limit" if self.allow_above_reduced_speed else
                  "the reduced rotational speed; above it only with allow_above_reduced_speed: "
                  "true in a fenced cell")
        _positive(self, "max_accel_mps2", PANDA_MAX_ACCEL_MPS2 / 2, "half the Panda's 13 m/s^2")
        _positive(self, "max_angular_accel_radps2", PANDA_MAX_ANGULAR_ACCEL_RADPS2 / 2,
                  "half the Panda's 25 rad/s^2")
        if not isinstance(self.allow_above_reduced_speed, bool):
            raise ValueError("allow_above_reduced_speed must be true or false")

    def _check_gripper(self):
        _within(self, "gripper_open_threshold", 0.05, 0.95)
        edge = min(self.gripper_open_threshold, 1.0 - self.gripper_open_threshold)
        _within(self, "gripper_hysteresis", 0.0, edge,
                f"must be within [0, {edge:.3f}): the band must stay inside [0, 1]", open_hi=True)
        _within(self, "gripper_min_toggle_interval_s", 0.2, 10.0)

    def _check_ladder(self):
        _positive(self, "stop_after_s", FRANKA_NODE_STOP_S,
                  "franka-node's own 2 s stop; ours must come first")
        _positive(self, "max_action_ttl_s", self.stop_after_s, "stop_after_s")
        if self.max_action_ttl_s >= self.stop_after_s:
            raise ValueError(f"max_action_ttl_s {self.max_action_ttl_s} must be below stop_after_s "
                             f"{self.stop_after_s}: the arm holds before it stops")
        _positive(self, "max_state_age_s", FRANKA_NODE_HOLD_S, "franka-node's 0.2 s hold")
        _positive(self, "max_stop_settle_s", FRANKA_NODE_SETTLE_MAX_S + 1.0,
                  "franka-node's longest settle (5 s) and a second")
        if self.max_stop_settle_s < self.max_state_age_s:
            raise ValueError(f"max_stop_settle_s {self.max_stop_settle_s} must be at least "
                             f"max_state_age_s {self.max_state_age_s}")

    # -- derived ---------------------------------------------------------------------------------

    @property
    def reach_limit_m(self) -> float:
        """The largest allowed TCP distance from reach_center_m."""
        return self.reach_m - self.reach_margin_m

    @property
    def gripper_close_below(self) -> float:
        return self.gripper_open_threshold - self.gripper_hysteresis

    @property
    def gripper_open_above(self) -> float:
        return self.gripper_open_threshold + self.gripper_hysteresis

    def action_range(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(low, high) of the normalised action range, per dimension (7,)."""
        t, r = self.max_step_translation_m, self.max_step_rotation_rad
        return (-t, -t, -t, -r, -r, -r, 0.0), (t, t, t, r, r, r, 1.0)


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive(limits, name: str, most: float, what: str) -> None:
    value = getattr(limits, name)
    if not (_finite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    if value > most:
        raise ValueError(f"{name} {value} is above {most:g} ({what}); lower it")


def _within(limits, name: str, lo: float, hi: float, message: str = "", open_hi=False) -> None:
    value = getattr(limits, name)
    ok = _finite(value) and lo <= value and (value < hi if open_hi else value <= hi)
    if not ok:
        raise ValueError(f"{name} {value!r}: " + (message or f"must be within [{lo:g}, {hi:g}]"))
