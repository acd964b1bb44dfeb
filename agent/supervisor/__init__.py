"""The supervisor: worker processes, health, restarts, episodes.

`run_agent(cfg, ...)` is the whole `ecot-agent run`: make the run directory, open the bus
anchor, start the workers, run the episodes, stop everything in order.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import yaml

from ..bus.keys import Keys
from ..bus.session import Bus, BusError, open_session
from ..config import AgentConfig, as_dict
from .episodes import EpisodeError, EpisodeResult, EpisodeRunner
from .health import HealthTracker
from .runner import Supervisor, SupervisorError

log = logging.getLogger("ecot.supervisor")

__all__ = ["run_agent", "RunError", "EpisodeResult", "make_run_dir"]


class RunError(RuntimeError):
    """The run failed; the message is the one line to print."""


def make_run_dir(cfg: AgentConfig) -> tuple[str, Path]:
    run_id = time.strftime("%Y%m%d-%H%M%S")
    base = Path(cfg.logger.dir)
    run_dir, n = base / run_id, 1
    while run_dir.exists():
        n += 1
        run_dir = base / f"{run_id}-{n}"
    run_dir.mkdir(parents=True)
    return run_dir.name, run_dir


def write_config(cfg: AgentConfig, path: Path) -> None:
    path.write_text(yaml.safe_dump(as_dict(cfg), sort_keys=False))


NOTIFY_VARS = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


def _worker_env() -> dict:
    """The workers' environment: systemd's notify socket and watchdog are the supervisor's."""
    return {k: v for k, v in os.environ.items() if k not in NOTIFY_VARS}


def _preflight(cfg: AgentConfig, session) -> None:
    from ..hardware.preflight import all_passed, format_results, run_preflight
    results = run_preflight(cfg, session=session)
    log.warning("%s", format_results(results))
    if not all_passed(results):
        failed = "; ".join(f"{r.name}: {r.detail}" for r in results if not r.ok)
        raise RunError(f"preflight failed: {failed}")


def run_agent(cfg: AgentConfig, *, stopping: threading.Event | None = None,
              on_episode=None, on_tick=None, on_trace=None,
              preflight: bool | None = None) -> tuple[list[EpisodeResult], Path]:
    """Runs `cfg.episodes.count` episodes; returns their results and the run directory.
    `preflight`: run the checklist once the workers are up (default: under systemd); under
    systemd READY=1 follows it and the watchdog is pinged from the episode loop."""
    from ..hardware.sdnotify import Notifier
    notifier = Notifier.from_env()
    pinger = notifier.watchdog_pinger()
    preflight = notifier.enabled if preflight is None else preflight
    stopping = stopping or threading.Event()
    run_id, run_dir = make_run_dir(cfg)
    # The workers read the resolved config of this run; it is kept with the logs.
    cfg = replace(cfg, logger=replace(cfg.logger, dir=str(run_dir)))
    config_path = run_dir / "config.yaml"
    write_config(cfg, config_path)
    try:
        session = open_session(cfg.bus, listen_anchor=True)
    except BusError as e:
        raise RunError(str(e)) from None
    results: list[EpisodeResult] = []
    with session:
        bus, keys = Bus(session), Keys(cfg.robot, cfg.camera.name)
        health = HealthTracker(session, keys)
        sup = Supervisor(cfg, config_path, run_dir, health, stopping, env=_worker_env())

        def tick(elapsed_s, steps):
            if pinger is not None:
                pinger.maybe_ping()
            if on_tick is not None:
                on_tick(elapsed_s, steps)

        runner = EpisodeRunner(cfg, bus, keys, run_dir, health, stopping, tick, on_trace)
        try:
            notifier.status("starting workers")
            sup.start_all()
            if preflight:
                notifier.status("preflight")
                _preflight(cfg, session)
            notifier.ready(f"{len(sup.procs)} workers healthy; running {cfg.episodes.count} "
                           "episodes")
            for i in range(cfg.episodes.count):
                if stopping.is_set():
                    break
                result = runner.run(i, run_id)
                results.append(result)
                if on_episode is not None:
                    on_episode(result)
                time.sleep(0.5)  # the logger closes the episode's file
        except (SupervisorError, EpisodeError) as e:
            raise RunError(str(e)) from None
        finally:
            notifier.stopping("stopping the workers")
            sup.stop_all(before_stop=lambda: runner.disarm("supervisor stopping")
                         if health.alive("executor") else None)
            health.close()
            bus.close()
        if sup.failure:
            raise RunError(sup.failure)
    return results, run_dir


def install_signal_stop(stopping: threading.Event) -> None:
    """SIGTERM and SIGINT set `stopping`: the run ends its episode and stops in order."""
    def handler(signum, frame):
        if stopping.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now
        stopping.set()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
