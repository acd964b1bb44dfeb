"""The lifecycle every worker process shares: config, bus session, liveliness, signals, close.

    def body(ctx: WorkerContext) -> None:
        ...set up subscribers...
        ctx.ready()                 # declares ecot/<robot>/health/<name>
        while not ctx.stopping.wait(0.1):
            ...

    raise SystemExit(run_worker("executor", worker_argv(None), body))

SIGTERM and SIGINT set `ctx.stopping`; the session is closed on every exit path, so the
process never hangs on an open Zenoh session.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from dataclasses import dataclass, field
from typing import Callable

from .bus.keys import Keys
from .bus.session import Bus, BusError, open_session
from .config import AgentConfig, ConfigError, load_config

log = logging.getLogger("ecot.worker")


@dataclass
class WorkerContext:
    name: str
    cfg: AgentConfig
    keys: Keys
    bus: Bus
    stopping: threading.Event = field(default_factory=threading.Event)
    _token: object = None

    def ready(self) -> None:
        """Report healthy: declare this worker's liveliness token."""
        if self._token is None:
            self._token = self.bus.token(self.keys.health(self.name))
            log.info("%s: ready", self.name)


def worker_argv(argv: list[str] | None) -> str:
    """The config path of a worker's command line: `python -m MODULE --config FILE`."""
    import argparse
    parser = argparse.ArgumentParser(description="an ecot-agent worker process")
    parser.add_argument("--config", required=True, help="the run's YAML config")
    return parser.parse_args(argv).config


def setup_logging(name: str, level: int = logging.INFO) -> None:
    logging.basicConfig(level=level, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")


def install_stop_signals(stopping: threading.Event) -> None:
    def handler(signum, frame):
        stopping.set()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def run_worker(name: str, config_path: str, body: Callable[[WorkerContext], None]) -> int:
    """Runs `body` as the worker `name`; returns the exit code (0 on a clean stop)."""
    setup_logging(name)
    try:
        cfg = load_config(config_path)
    except ConfigError as e:
        log.error("%s: bad config: %s", name, e)
        return 2
    stopping = threading.Event()
    install_stop_signals(stopping)
    try:
        session = open_session(cfg.bus)
    except BusError as e:
        log.error("%s: %s", name, e)
        return 3
    with session:
        bus = Bus(session)
        ctx = WorkerContext(name, cfg, Keys(cfg.robot, cfg.camera.name), bus, stopping)
        try:
            body(ctx)
            return 0
        except KeyboardInterrupt:
            return 0
        except Exception:
            log.exception("%s: failed", name)
            return 1
        finally:
            bus.close()
