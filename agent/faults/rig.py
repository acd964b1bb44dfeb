"""The agent under test, for real: a config with ports of its own, `ecot-agent run` as a
subprocess, and a read-only `Observer` on its bus (twin state, safety events, executor status,
liveliness) and on the arm's franka-node state. Nothing here is a hook in the product: every
fault is injected from outside the agent's processes.

    with AgentRun.start(make_config(tmp, episodes={"max_duration_s": 60})) as run:
        run.wait_moving()
        ...inject...
        run.observer.speeds(since_ns)
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
SIM_CONFIG = ROOT / "configs" / "sim.yaml"


class RigError(RuntimeError):
    """The agent under test did not come up, or went away."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_config(work_dir: Path, base: Path = SIM_CONFIG, **sections) -> Path:
    """`base` with fresh ports, a robot name and a run dir of its own; `sections` update it
    (`{"safety": {"max_speed_mps": 0.5}}` replaces one field). The policy is the twin's expert
    unless `sections` names another: the faults are the agent's, and the expert's motion is
    what docs/faults.md's figures were measured on (sim.yaml's default is the twin policy)."""
    cfg = yaml.safe_load(base.read_text())
    cfg["policy"] = {"kind": "expert", "rate_hz": cfg.get("policy", {}).get("rate_hz", 5.0)}
    cfg["robot"] = f"f{os.getpid()}x{free_port()}"
    cfg.setdefault("bus", {})["anchor"] = f"tcp/127.0.0.1:{free_port()}"
    cfg.setdefault("arm", {})["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
    cfg.setdefault("logger", {})["dir"] = str(work_dir / "runs")
    for name, values in sections.items():
        if isinstance(values, dict):
            cfg.setdefault(name, {}).update(values)
        else:
            cfg[name] = values
    work_dir.mkdir(parents=True, exist_ok=True)
    path = work_dir / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def agent_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "agent.cli", *args]


def agent_env() -> dict:
    return dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")


@dataclass
class Sample:
    t_ns: int       # this host's monotonic clock, when it was stamped (twin) or received
    data: dict = field(default_factory=dict)


class Observer:
    """Records what the agent says on its bus, stamped on this host's monotonic clock."""

    def __init__(self, config_path: Path):
        import franka_node

        from ..bus.keys import Keys
        from ..bus.messages import Command, EpisodeEvent, ExecutorStatus, SafetyEvent, TwinState
        from ..bus.session import Bus, open_session
        from ..config import load_config
        self.cfg = cfg = load_config(config_path)
        self.keys = keys = Keys(cfg.robot, cfg.camera.name)
        self.session = open_session(cfg.bus)
        self.bus = Bus(self.session)
        self._lock = threading.Lock()
        self.twin: list[tuple[int, float, np.ndarray]] = []   # (t_mono_ns, t_sim_s, xyz)
        self.events: list[Sample] = []
        self.status: list[Sample] = []
        self.episodes: list[Sample] = []
        self.health: list[Sample] = []
        self.commands: list[Sample] = []
        self.phases: list[Sample] = []
        self.bus.subscribe(keys.twin_state, TwinState, self._on_twin)
        self.bus.subscribe(keys.safety_event, SafetyEvent, self._rec(self.events))
        self.bus.subscribe(keys.executor_status, ExecutorStatus, self._rec(self.status))
        self.bus.subscribe(keys.episode, EpisodeEvent, self._rec(self.episodes))
        self.bus.subscribe(keys.command, Command, self._rec(self.commands))
        self._live = self.session.liveliness().declare_subscriber(
            keys.health_all, self._on_health, history=True)
        self.node = franka_node.Node(cfg.arm.endpoint)
        self.arm = self.node.arm(cfg.arm.name)
        self.arm.on_state(self._on_arm)

    def _rec(self, into: list):
        def on(msg, key):
            with self._lock:
                into.append(Sample(time.monotonic_ns(), msg.to_dict()))
        return on

    def _on_twin(self, msg, key) -> None:
        with self._lock:
            self.twin.append((msg.t_mono_ns, msg.t_sim_s, np.array(msg.ee_pose[:3])))

    def _on_health(self, sample) -> None:
        import zenoh
        worker = self.keys.worker_of(str(sample.key_expr))
        with self._lock:
            self.health.append(Sample(time.monotonic_ns(), {
                "worker": worker, "alive": sample.kind == zenoh.SampleKind.PUT}))

    def _on_arm(self, state) -> None:
        with self._lock:
            if not self.phases or self.phases[-1].data["phase"] != state.phase:
                self.phases.append(Sample(time.monotonic_ns(), {"phase": state.phase,
                                                                "mode": state.robot_mode}))

    # -- reading -----------------------------------------------------------------------------

    def speeds(self, since_ns: int = 0) -> list[tuple[int, float, np.ndarray]]:
        """(t_mono_ns, TCP speed m/s over the twin's own sim clock, position) per TwinState."""
        with self._lock:
            pts = [p for p in self.twin if p[0] >= since_ns - 200_000_000]
        out = []
        for (_, s0, p0), (t1, s1, p1) in zip(pts, pts[1:]):
            if 0 < s1 - s0 < 1.0 and t1 >= since_ns:  # a restart or reset rewinds the sim clock
                out.append((t1, float(np.linalg.norm(p1 - p0) / (s1 - s0)), p1))
        return out

    def latest_speed(self) -> float:
        s = self.speeds(time.monotonic_ns() - 300_000_000)
        return s[-1][1] if s else 0.0

    def snapshot(self, name: str) -> list[Sample]:
        with self._lock:
            return list(getattr(self, name))

    def close(self) -> None:
        for closer in (self._live.undeclare, self.bus.close, self.session.close, self.node.close):
            try:
                closer()
            except Exception:  # closing a test observer must never mask the result
                pass


class AgentRun:
    """`ecot-agent run` as a subprocess, its stderr lines stamped as they arrive."""

    def __init__(self, config_path: Path):
        self.config_path = config_path
        self.cfg = yaml.safe_load(config_path.read_text())
        self.runs_dir = Path(self.cfg["logger"]["dir"])
        self.proc = subprocess.Popen(
            agent_cmd("run", "--config", str(config_path), "--json", "--quiet"),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=agent_env(), cwd=ROOT)
        self.lines: list[tuple[int, str]] = []
        self.stdout = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.observer: Observer | None = None

    @classmethod
    def start(cls, config_path: Path, timeout_s: float = 90.0) -> "AgentRun":
        run = cls(config_path)
        try:
            run.wait_workers(timeout_s)
            run.observer = Observer(config_path)
        except BaseException:
            run.stop()
            raise
        return run

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append((time.monotonic_ns(), line.rstrip("\n")))

    @property
    def run_dir(self) -> Path | None:
        dirs = sorted(p for p in self.runs_dir.iterdir() if p.is_dir()) if self.runs_dir.exists() \
            else []
        return dirs[-1] if dirs else None

    def pids(self) -> dict:
        d = self.run_dir
        try:
            return json.loads((d / "pids.json").read_text()) if d else {}
        except (OSError, ValueError):
            return {}

    def pid(self, worker: str) -> int:
        return int(self.pids()[worker]["pid"])

    def wait_workers(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RigError(f"the agent exited ({self.proc.returncode}): {self.tail()}")
            if "policy" in self.pids():
                return
            time.sleep(0.1)
        raise RigError("the agent's workers did not start in time")

    def wait_moving(self, speed_mps: float = 0.02, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RigError(f"the agent exited ({self.proc.returncode}): {self.tail()}")
            if self.observer.latest_speed() >= speed_mps:
                return
            time.sleep(0.02)
        raise RigError("the arm never moved")

    def lines_since(self, t_ns: int) -> list[tuple[int, str]]:
        return [(t, ln) for t, ln in list(self.lines) if t >= t_ns]

    def tail(self, n: int = 5) -> str:
        return " | ".join(ln for _, ln in self.lines[-n:])

    def stop(self, timeout_s: float = 40.0) -> int:
        if self.observer is not None:
            self.observer.close()
            self.observer = None
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        self._reader.join(2.0)
        self.stdout = self.proc.stdout.read() if self.proc.stdout else ""
        return self.proc.returncode
