"""The individual preflight checks. Each returns a `CheckResult`; none raises for a failed
item (an exception inside a check is turned into a failure by the runner)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..config import AgentConfig

GiB = 1 << 30


@dataclass(frozen=True)
class CheckResult:
    name: str
    ok: bool
    detail: str
    skipped: bool = False

    @property
    def status(self) -> str:
        return "SKIP" if self.skipped else ("PASS" if self.ok else "FAIL")


def passed(name, detail):
    return CheckResult(name, True, detail)


def failed(name, detail):
    return CheckResult(name, False, detail)


def skipped(name, detail):
    return CheckResult(name, True, detail, skipped=True)


# -- the arm -------------------------------------------------------------------------------


def arm_checks(cfg: AgentConfig) -> list[CheckResult]:
    """node reachable, lease free, robot idle without errors: one state read answers all three."""
    import franka_node
    import zenoh

    where = f"franka/{cfg.arm.name}/state at {cfg.arm.endpoint}"
    try:
        node = franka_node.Node(cfg.arm.endpoint)
    except zenoh.ZError as e:
        return [failed("arm: node reachable", f"cannot open a session to {cfg.arm.endpoint}: {e}"),
                skipped("arm: lease free", "node not reachable"),
                skipped("arm: robot idle, no errors", "node not reachable")]
    try:
        state = node.arm(cfg.arm.name).state(timeout=cfg.arm.connect_timeout_s)
    except franka_node.NodeError as e:
        who = ("the twin (python -m sim_twin.serve)" if cfg.mode == "sim"
               else "franka-node on the RT PC")
        return [failed("arm: node reachable",
                       f"no state from {where} within {cfg.arm.connect_timeout_s:.0f} s ({e}); "
                       f"is {who} running and the endpoint right?"),
                skipped("arm: lease free", "node not reachable"),
                skipped("arm: robot idle, no errors", "node not reachable")]
    finally:
        node.close()
    out = [passed("arm: node reachable", f"{where}: phase {state.phase}")]
    if state.holder == 0:
        out.append(passed("arm: lease free", "no client holds the arm"))
    else:
        out.append(failed("arm: lease free", f"client {state.holder} holds the arm: stop the other "
                          "agent or panel, or wait for its lease to lapse (~1 s after it exits)"))
    hint = {"user_stopped": "release the external activation device (user stop)",
            "reflex": "a reflex stopped the robot: clear it in Desk, then recover",
            "guiding": "the arm is in guiding mode: release the pilot buttons",
            "move": "the arm is moving under another controller",
            "automatic_error_recovery": "wait for the error recovery to finish"}
    if state.robot_mode == "idle" and not state.has_errors and state.phase != "faulted":
        out.append(passed("arm: robot idle, no errors", f"robot mode idle, phase {state.phase}"))
    else:
        why = hint.get(state.robot_mode, "check Desk")
        if state.has_errors or state.phase == "faulted":
            why = "the robot reports errors: clear them in Desk / franka-node `recover`, " + why
        out.append(failed("arm: robot idle, no errors",
                          f"robot mode {state.robot_mode}, phase {state.phase}, errors "
                          f"{state.has_errors}: {why}"))
    return out


# -- the camera ----------------------------------------------------------------------------


def camera_config_check(cfg: AgentConfig) -> CheckResult:
    from drivers.realsense_config import RealSenseConfig

    c = cfg.camera
    try:
        RealSenseConfig(width=c.width, height=c.height, fps=c.fps, depth=c.depth, serial=c.serial)
    except ValueError as e:
        return failed("camera: D455 mode", str(e))
    return passed("camera: D455 mode", f"{c.width}x{c.height} at {c.fps} fps"
                  + (f", serial {c.serial}" if c.serial else ", the only camera present"))


# The share of camera.fps that passes: a D455 on USB 3 delivers its rate (under 80 % means a
# USB 2 link, a loaded CPU, or auto-exposure lengthening frames in dim light); the twin renders
# on the CPU as fast as it can, so half its rate passes.
MIN_RATE_RATIO = {"real": 0.8, "sim": 0.5}


def camera_rate(cfg: AgentConfig, session, window_s: float = 2.0,
                min_ratio: float | None = None) -> CheckResult:
    """Counts valid color frames on the bus for `window_s` and compares the rate with the
    configured fps."""
    min_ratio = MIN_RATE_RATIO[cfg.mode] if min_ratio is None else min_ratio
    from ..bus.keys import Keys
    from ..bus.messages import Frame
    from ..bus.session import Bus

    key = Keys(cfg.robot, cfg.camera.name).camera("color")
    stamps, sizes, lock = [], set(), threading.Lock()

    def on_frame(msg, _key):
        with lock:
            stamps.append(time.monotonic())
            sizes.add((msg.width, msg.height))

    bus = Bus(session)
    try:
        bus.subscribe(key, Frame, on_frame)
        time.sleep(window_s)
    finally:
        bus.close()
    name = f"camera: streaming at {cfg.camera.fps} fps"
    who = "the twin" if cfg.mode == "sim" else "the camera worker (python -m drivers.camera_worker)"
    if not stamps:
        bad = bus.total_malformed()
        extra = f"; {bad} malformed messages there" if bad else ""
        return failed(name, f"nobody is publishing on {key} ({window_s:.0f} s){extra}: "
                      f"is {who} running?")
    if len(stamps) < 2:
        return failed(name, f"1 frame on {key} in {window_s:.0f} s: far under {cfg.camera.fps} fps")
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    want = (cfg.camera.width, cfg.camera.height)
    if want not in sizes:
        return failed(name, f"frames on {key} are {sorted(sizes)}, the config says {want}")
    if rate < min_ratio * cfg.camera.fps:
        return failed(name, f"{rate:.1f} fps on {key}, under {min_ratio:.0%} of {cfg.camera.fps}:"
                      " USB 2 link, CPU load, or lighting (auto-exposure lowers the rate)?")
    return passed(name, f"{rate:.1f} fps on {key}")


# -- the model, the GPU, the disk ----------------------------------------------------------


def _stats_check(stats_file: Path, unnorm_key: str) -> tuple[bool, str]:
    data = json.loads(stats_file.read_text())
    if not unnorm_key:
        if len(data) != 1:
            return False, f"{stats_file}: several datasets {sorted(data)}; set policy.unnorm_key"
        unnorm_key = next(iter(data))
    if unnorm_key not in data:
        return False, f"{stats_file}: no unnorm_key {unnorm_key!r}; choose one of {sorted(data)}"
    action = data[unnorm_key].get("action", {})
    if not ("q01" in action and "q99" in action and len(action["q01"]) == len(action["q99"])):
        return False, f"{stats_file}: {unnorm_key}.action lacks q01/q99"
    return True, f"unnorm_key {unnorm_key!r} ({len(action['q01'])}-D actions)"


def model_check(cfg: AgentConfig) -> CheckResult:
    """Reads config.json and dataset_statistics.json only: no torch, no weights loaded. A
    reasoner hook `agent.reasoner.preflight.check_model(cfg) -> (ok, detail)` takes over when
    present (it knows the shipped `twin`/`tiny` names)."""
    name = "model: checkpoint and unnorm_key"
    if cfg.policy.kind == "expert":
        return skipped(name, "expert policy")
    try:
        from ..reasoner.preflight import check_model  # optional hook
    except ImportError:
        check_model = None
    if check_model is not None:
        ok, detail = check_model(cfg)
        return CheckResult(name, bool(ok), detail)
    return model_files_check(cfg)


def model_files_check(cfg: AgentConfig) -> CheckResult:
    """The checkpoint directory `policy.model`: config.json, weights, and the unnorm_key in
    dataset_statistics.json."""
    from ..reasoner.checkpoints import TINY_LAYOUTS, shipped_twin
    name = "model: checkpoint and unnorm_key"
    if cfg.policy.model in TINY_LAYOUTS:
        return skipped(name, f"policy.model {cfg.policy.model!r}: a random checkpoint made "
                             "locally on first use (tests and benchmarks, not a policy)")
    ckpt = shipped_twin() if cfg.policy.model == "twin" else Path(cfg.policy.model).expanduser()
    if not ckpt.is_dir():
        where = f" ({ckpt})" if cfg.policy.model == "twin" else ""
        return failed(name, f"policy.model {cfg.policy.model!r}{where}: no such directory (a "
                      "checkpoint directory in HF layout, copied to the robot PC; no download "
                      "at run time)")
    try:
        meta = json.loads((ckpt / "config.json").read_text())
    except (OSError, ValueError) as e:
        return failed(name, f"{ckpt}/config.json: {e}")
    weights = [p.name for p in ckpt.iterdir() if p.suffix in (".safetensors", ".bin", ".pt")]
    if not weights:
        return failed(name, f"{ckpt}: no weights (*.safetensors)")
    stats = ckpt / "dataset_statistics.json"
    if not stats.is_file():
        return failed(name, f"{ckpt}: no dataset_statistics.json (needed to un-normalise actions)")
    ok, detail = _stats_check(stats, cfg.policy.unnorm_key)
    kind = meta.get("model_type") or ",".join(meta.get("architectures", [])) or "?"
    return CheckResult(name, ok, f"{ckpt.name} ({kind}, {len(weights)} weight files): {detail}")


def gpu_check(cfg: AgentConfig) -> CheckResult:
    name = "gpu: present for policy.device cuda"
    if cfg.policy.device != "cuda":
        return skipped(name, f"policy on {cfg.policy.device}")
    smi = shutil.which("nvidia-smi")
    if smi:
        try:
            out = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=15)
        except subprocess.TimeoutExpired:
            return failed(name, "nvidia-smi -L hung for 15 s: the driver is in a bad state")
        gpus = [line for line in out.stdout.splitlines() if line.startswith("GPU ")]
        if out.returncode == 0 and gpus:
            return passed(name, "; ".join(gpus))
        return failed(name, f"nvidia-smi: {(out.stderr or out.stdout).strip()[:200]}")
    proc = Path("/proc/driver/nvidia/gpus")
    if proc.is_dir() and any(proc.iterdir()):
        return passed(name, f"{len(list(proc.iterdir()))} GPU(s) in {proc}")
    return failed(name, "no NVIDIA GPU (no nvidia-smi, no /proc/driver/nvidia): install the "
                  "driver, or set policy.device cpu, or run the reasoner on the GPU host")


def _mcap_bytes(root: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(root):
        total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files if f.endswith(".mcap"))
    return total


def disk_check(cfg: AgentConfig, min_free_bytes: int | None = None) -> CheckResult:
    """Free space for the logger's disk budget: what is still missing of the budget (it deletes
    the oldest recordings beyond it) must be free, and at least 1 GiB."""
    name = "disk: room for the log budget"
    if not cfg.logger.enabled:
        return skipped(name, "logger disabled")
    try:
        from ..logger.settings import LoggerSettings
        budget = LoggerSettings.from_config(cfg.logger).disk_budget_bytes
    except ImportError:
        budget = 50 * GiB
    root = Path(cfg.logger.dir).expanduser().resolve()
    probe = root
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    used = _mcap_bytes(root) if root.is_dir() else 0
    need = min_free_bytes if min_free_bytes is not None else max(GiB, budget - used)
    text = (f"{free / GiB:.1f} GiB free at {probe}, {used / GiB:.1f} GiB of recordings, "
            f"budget {budget / GiB:.0f} GiB")
    if free < need:
        return failed(name, f"{text}: need {need / GiB:.1f} GiB free; delete old runs or lower "
                      "the logger's disk budget")
    return passed(name, text)
