"""Preflight: the checklist that must pass before the agent says READY (and before an operator
arms). `run_preflight(cfg)` returns one `CheckResult` per item; `ecot-agent preflight` prints
them and exits non-zero if any failed.

Items: the config's camera mode (real), the franka-node (reachable, lease free, robot idle
without errors), the camera's rate on the bus, the model and its unnorm_key, the GPU, the disk.
"""

from __future__ import annotations

import logging
from typing import Iterable

from ..config import AgentConfig
from .checks import (CheckResult, arm_checks, camera_config_check, camera_rate, disk_check,
                     failed, gpu_check, model_check)

__all__ = ["CheckResult", "run_preflight", "format_results", "CHECK_GROUPS"]

log = logging.getLogger("ecot.preflight")

# Names accepted by `skip=`: arm, camera, model, gpu, disk.
CHECK_GROUPS = ("arm", "camera", "model", "gpu", "disk")


def _guarded(group: str, fn, *args) -> list[CheckResult]:
    try:
        out = fn(*args)
    except Exception as e:  # a check that crashes is a failed item, not a crashed preflight
        log.exception("preflight: %s check failed", group)
        return [failed(f"{group}: check ran", f"{type(e).__name__}: {e}")]
    return out if isinstance(out, list) else [out]


def _camera(cfg: AgentConfig, session, window_s: float) -> list[CheckResult]:
    from ..bus.session import BusError, open_session

    out = [camera_config_check(cfg)] if cfg.mode == "real" else []
    if session is not None:
        return out + [camera_rate(cfg, session, window_s)]
    try:
        try:  # nobody holds the anchor: be it for the window, so publishers can reach us
            own = open_session(cfg.bus, listen_anchor=True)
        except BusError:
            own = open_session(cfg.bus)
    except BusError as e:
        return out + [failed("camera: streaming", f"cannot open the bus: {e}")]
    with own:
        return out + [camera_rate(cfg, own, window_s)]


def run_preflight(cfg: AgentConfig, *, session=None, skip: Iterable[str] = (),
                  camera_window_s: float = 2.0,
                  min_free_bytes: int | None = None) -> list[CheckResult]:
    """Every preflight item for `cfg`, in order. `session`: a Zenoh session on the agent's bus
    to listen on (the supervisor's); without one, a session is opened for the camera check.
    `skip`: groups of `CHECK_GROUPS` to leave out (e.g. `gpu` and `model` when the reasoner
    runs on another host). Takes about `camera_window_s` plus the arm's reply time."""
    skip = set(skip)
    unknown = skip - set(CHECK_GROUPS)
    if unknown:
        raise ValueError(f"unknown preflight groups {sorted(unknown)}; use {', '.join(CHECK_GROUPS)}")
    results: list[CheckResult] = []
    if "arm" not in skip:
        results += _guarded("arm", arm_checks, cfg)
    if "camera" not in skip:
        results += _guarded("camera", _camera, cfg, session, camera_window_s)
    if "model" not in skip:
        results += _guarded("model", model_check, cfg)
    if "gpu" not in skip:
        results += _guarded("gpu", gpu_check, cfg)
    if "disk" not in skip:
        results += _guarded("disk", disk_check, cfg, min_free_bytes)
    return results


def all_passed(results: list[CheckResult]) -> bool:
    return all(r.ok for r in results)


def format_results(results: list[CheckResult]) -> str:
    width = max((len(r.name) for r in results), default=0)
    lines = [f"[{r.status}] {r.name:<{width}}  {r.detail}" for r in results]
    failures = sum(not r.ok for r in results)
    lines.append(f"preflight: {'all passed' if not failures else f'{failures} failed'} "
                 f"({len(results)} items)")
    return "\n".join(lines)
