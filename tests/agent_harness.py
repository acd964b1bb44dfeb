"""Helpers for tests that run the real agent: a config with ports of its own, the CLI as a
subprocess, and a read-only watcher of the arm's franka-node state."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def write_config(tmp_path: Path, **sections) -> Path:
    """configs/sim.yaml with fresh ports, a robot name and a run dir of the test's own, and the
    twin's expert unless a test names another policy: the fault bench's config
    (`agent.faults.rig.make_config`), as these tests are of the agent too."""
    from agent.faults.rig import make_config
    return make_config(tmp_path, **sections)


def agent_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "agent.cli", *args]


def run_agent(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run(agent_cmd(*args), capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=ROOT)


def start_agent(*args: str) -> subprocess.Popen:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.Popen(agent_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=ROOT)


def run_dirs(tmp_path: Path) -> list[Path]:
    base = tmp_path / "runs"
    return sorted(p for p in base.iterdir() if p.is_dir()) if base.exists() else []


def read_pids(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "pids.json").read_text())
    except (OSError, ValueError):
        return {}


class ArmWatcher:
    """Reads franka/<arm>/state with the real client (no lease): TCP position and speed."""

    def __init__(self, endpoint: str, arm: str):
        import franka_node
        self.node = franka_node.Node(endpoint)
        self.arm = self.node.arm(arm)
        self._lock = threading.Lock()
        self.samples: list[tuple[float, np.ndarray]] = []  # (t_node_s, position)
        self.arm.on_state(self._on_state)

    def _on_state(self, state) -> None:
        with self._lock:
            self.samples.append((state.t_node_ns * 1e-9, np.array(state.position)))

    def speed_series(self, since_s: float = 0.0) -> list[tuple[float, float]]:
        """(t_node_s, speed m/s) over successive states, smoothed over 3 samples."""
        with self._lock:
            pts = [s for s in self.samples if s[0] >= since_s]
        out = []
        for (t0, p0), (t1, p1) in zip(pts, pts[3:]):
            if t1 > t0:
                out.append((t1, float(np.linalg.norm(p1 - p0) / (t1 - t0))))
        return out

    def latest_speed(self) -> float:
        series = self.speed_series(time.monotonic() - 0.2)
        return series[-1][1] if series else 0.0

    def close(self) -> None:
        self.node.close()


class TwinWatcher:
    """The twin's privileged state on the bus (20 Hz, published through a stop's settle too):
    TCP position by monotonic time, for speeds the arm's own state cannot show. A speed is the
    TCP's move over the *simulated* time between two states (the twin's physics clock: a twin
    catching up after the CPU was busy steps many physics steps in a short wall time, which
    over monotonic time would read as a fast move), stamped with the later state's monotonic
    time for the test's windows."""

    def __init__(self, config_path: Path):
        from agent.bus.keys import Keys
        from agent.bus.messages import TwinState
        from agent.bus.session import Bus, open_session
        from agent.config import load_config
        cfg = load_config(config_path)
        self.session = open_session(cfg.bus)
        self.bus = Bus(self.session)
        self._lock = threading.Lock()
        self.samples: list[tuple[float, float, np.ndarray]] = []  # (t_mono_s, t_sim_s, xyz m)
        self.bus.subscribe(Keys(cfg.robot).twin_state, TwinState, self._on_state)

    def _on_state(self, msg, key) -> None:
        with self._lock:
            self.samples.append((msg.t_mono_ns * 1e-9, msg.t_sim_s, np.array(msg.ee_pose[:3])))

    def speed_series(self, since_s: float = 0.0) -> list[tuple[float, float]]:
        """(t_mono_s, speed m/s over simulated time) over successive states."""
        with self._lock:
            pts = [s for s in self.samples if s[0] >= since_s]
        return [(m1, float(np.linalg.norm(p1 - p0) / (t1 - t0)))
                for (_, t0, p0), (m1, t1, p1) in zip(pts, pts[1:]) if t1 > t0]

    def close(self) -> None:
        self.bus.close()
        self.session.close()
