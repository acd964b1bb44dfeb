"""The run config: the shipped files validate; bad keys and values are named with the fix."""

import subprocess
import sys
from pathlib import Path

import pytest

from agent.config import AgentConfig, ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", ["sim.yaml", "real.yaml"])
def test_shipped_configs_validate(name):
    path = ROOT / "configs" / name
    if not path.exists():
        pytest.skip(f"{name} not shipped yet")
    cfg = load_config(path)
    assert isinstance(cfg, AgentConfig)


def test_misspelt_key_names_the_closest(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key `physcs_hz`.*did you mean `physics_hz`"):
        load_config(write(tmp_path, "twin:\n  physcs_hz: 500\n"))


def test_misspelt_section_names_the_closest(tmp_path):
    with pytest.raises(ConfigError, match=r"`executer`.*did you mean `executor`"):
        load_config(write(tmp_path, "executer: {}\n"))


def test_wrong_type_names_key(tmp_path):
    with pytest.raises(ConfigError, match=r"executor.rate_hz: expected a number"):
        load_config(write(tmp_path, "executor:\n  rate_hz: fast\n"))


def test_bad_literal_names_options(tmp_path):
    with pytest.raises(ConfigError, match=r"mode: 'simm' is not one of 'sim', 'real'.*`sim`"):
        load_config(write(tmp_path, "mode: simm\n"))


def test_out_of_range_safety_limit_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match=r"safety.*max_step_translation_m"):
        load_config(write(tmp_path, "safety:\n  max_step_translation_m: 0.5\n"))


def test_policy_nice_out_of_range_names_key(tmp_path):
    with pytest.raises(ConfigError, match=r"policy.cpu_nice.*0..19"):
        load_config(write(tmp_path, "policy:\n  cpu_nice: 25\n"))


def test_policy_settle_out_of_range_names_key(tmp_path):
    with pytest.raises(ConfigError, match=r"policy.settle_s.*0..1 s"):
        load_config(write(tmp_path, "policy:\n  settle_s: 2.5\n"))


def test_reasoner_lowers_only_its_own_threads():
    """policy.cpu_nice: the calling thread (and threads it starts) go to the nice value; a
    thread started before keeps its own."""
    import os
    import threading
    from agent.reasoner.worker import lower_priority
    seen = {}

    def before_body():
        ready.wait()
        seen["before"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    ready = threading.Event()
    early = threading.Thread(target=before_body)
    early.start()

    def body():
        lower_priority(7)
        late = threading.Thread(target=lambda: seen.update(
            late=os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
        late.start()
        late.join()
        seen["self"] = os.getpriority(os.PRIO_PROCESS, 0)
        ready.set()

    t = threading.Thread(target=body)
    t.start()
    t.join()
    early.join()
    base = os.getpriority(os.PRIO_PROCESS, 0)
    assert seen["self"] == seen["late"] == 7     # a value, not an increment
    assert seen["before"] == base


def test_real_mode_refuses_auto_arm(tmp_path):
    text = ("mode: real\ncamera: {driver: realsense}\npolicy: {kind: reasoner}\n"
            "executor: {arm_on_start: true}\n")
    with pytest.raises(ConfigError, match=r"executor.arm_on_start"):
        load_config(write(tmp_path, text))


def test_config_is_frozen():
    cfg = AgentConfig()
    with pytest.raises(Exception):
        cfg.robot = "other"


def test_config_check_cli(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "agent.cli", "config", "check",
                         str(ROOT / "configs" / "sim.yaml")], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([sys.executable, "-m", "agent.cli", "config", "check",
                          str(write(tmp_path, "twin:\n  tsk: x\n"))], capture_output=True, text=True)
    assert bad.returncode != 0
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "did you mean `task`" in lines[0]
    assert "Traceback" not in bad.stderr
