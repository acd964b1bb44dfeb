"""The logger worker: subscribes to `ecot/<robot>/**`, queues raw samples without blocking
Zenoh's thread, and records them on a writer thread (`Recorder`). Built in `body(ctx)`."""

from __future__ import annotations

import json
import logging
import subprocess
import threading
import time
from pathlib import Path

from ..config import as_dict
from ..worker import WorkerContext
from .queue import DropQueue
from .recorder import Recorder
from .settings import LoggerSettings
from .sink import LiveView
from .topics import Router

log = logging.getLogger("ecot.logger")


def git_revision() -> str:
    """`git rev-parse HEAD` of the agent's checkout, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def run_meta(cfg) -> dict:
    return {"config_json": json.dumps(as_dict(cfg), default=str), "git_revision": git_revision(),
            "robot": cfg.robot, "mode": cfg.mode, "policy_kind": cfg.policy.kind,
            "policy_mode": cfg.policy.mode, "model": cfg.policy.model}


class WriterThread:
    """Pops the queue and feeds the recorder; ticks it for flushes, drains and rotation."""

    def __init__(self, queue: DropQueue, recorder: Recorder):
        self.queue, self.recorder = queue, recorder
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._last_tick = 0.0

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self.queue.pop(timeout=0.05)
            if item is None and self.queue.closed:
                break
            try:
                if item is not None:
                    self.recorder.handle(item)
                now = time.monotonic()
                if now - self._last_tick >= 0.05:
                    self._last_tick = now
                    self.recorder.tick()
            except Exception:  # a full disk or a bad file must not stop the recording loop
                self.errors += 1
                if self.errors <= 5 or self.errors % 1000 == 0:
                    log.exception("logger: writing failed (%d errors so far)", self.errors)
        try:
            self.recorder.close()
        except Exception:
            log.exception("logger: closing the recording failed")

    def stop(self, timeout_s: float = 10.0) -> None:
        self.queue.close()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("logger: the writer did not finish within %.0f s", timeout_s)


def body(ctx: WorkerContext, settings: LoggerSettings | None = None) -> None:
    cfg = ctx.cfg
    s = settings or LoggerSettings.from_config(cfg.logger)
    queue = DropQueue(s.queue_frames, s.queue_messages)
    live = LiveView(s.live_host, s.live_port, f"ecot-{cfg.robot}") if s.live else None
    recorder = Recorder(s, ctx.keys.root, run_meta(cfg), drops=queue.drops_snapshot,
                        depth=queue.depth, live=live)
    writer = WriterThread(queue, recorder)
    router = Router(ctx.keys.root)

    def on_sample(sample) -> None:  # Zenoh's thread: copy and queue, nothing else
        key = str(sample.key_expr)
        route = router.route(key)
        queue.push(key, sample.payload.to_bytes(), route is not None and route.droppable)

    writer.start()
    subs = [ctx.bus.session.declare_subscriber(ctx.keys.all, on_sample)]
    arm = None
    if s.arm_state_hz > 0:
        from .armstate import ArmStateTap
        arm = ArmStateTap(cfg, s.arm_state_hz, queue)
    ctx.ready()
    try:
        while not ctx.stopping.wait(0.2):
            pass
    finally:
        for sub in subs:
            sub.undeclare()
        if arm is not None:
            arm.close()
        writer.stop()
        if live is not None:
            live.close()
        log.info("logger: stopped (%d files, %d dropped, %d malformed, %d outside episodes)",
                 len(recorder.files_closed), sum(queue.drops_snapshot().values()),
                 sum(recorder.total.malformed.values()), recorder.total.outside_episode)
