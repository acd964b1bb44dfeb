"""The twin as a process, driven by the unmodified franka-node client over real Zenoh on
loopback: motion, the gripper, the guard's refusals, the watchdogs, lease loss, and the twin's
own keys on the agent bus (state, reset, camera)."""

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import franka_node
import numpy as np
import pytest
from franka_node import _wire as client_wire

from agent.bus.keys import Keys
from agent.bus.messages import CameraInfo, Frame, TwinState
from agent.bus.session import Bus, open_session
from agent.config import BusConfig

ARM = "panda"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(path, arm_port, anchor_port):
    path.write_text(f"""mode: sim
robot: twintest
bus:
  anchor: tcp/127.0.0.1:{anchor_port}
arm:
  endpoint: tcp/127.0.0.1:{arm_port}
  name: {ARM}
twin:
  task: pick_place_cube
  seed: 3
""")
    return path


def wait_until(predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("twin")
    arm_port, anchor_port = free_port(), free_port()
    config = write_config(tmp / "twin.yaml", arm_port, anchor_port)
    anchor = open_session(BusConfig(anchor=f"tcp/127.0.0.1:{anchor_port}"), listen_anchor=True)
    keys = Keys("twintest", "front")
    healthy = threading.Event()
    sub = anchor.liveliness().declare_subscriber(keys.health("twin"), lambda s: healthy.set(),
                                                 history=True)
    log = open(tmp / "twin.log", "w+")
    proc = subprocess.Popen([sys.executable, "-m", "sim_twin.serve", "--config", str(config)],
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        if not healthy.wait(30):
            log.seek(0)
            pytest.fail(f"the twin never declared its health token:\n{log.read()}")
        node = franka_node.Node(f"tcp/127.0.0.1:{arm_port}")
        yield SimpleNamespace(proc=proc, endpoint=f"tcp/127.0.0.1:{arm_port}", node=node,
                              anchor=anchor, bus=Bus(anchor), keys=keys, config=config)
        node.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = "hung"
        sub.undeclare()
        anchor.close()
        log.seek(0)
        output = log.read()
        assert rc == 0, f"the twin did not stop cleanly on SIGTERM ({rc}):\n{output[-3000:]}"


def test_client_moves_the_arm_5_cm_and_the_gripper(twin):
    with twin.node.arm(ARM) as arm:
        start = arm.state(timeout=5).position.copy()
        with arm.cartesian_targets() as t:
            t.move_by([0.0, 0.0, 0.05])
            t.wait(timeout=10)
        assert arm.gripper.move(0.04)
        moved = arm.state().position - start
        assert moved[2] == pytest.approx(0.05, abs=0.005)
        assert np.linalg.norm(moved[:2]) < 0.005
        assert arm.gripper.state().width == pytest.approx(0.04, abs=0.003)
        assert arm.gripper.move(0.08)


def enable_raw(arm):
    """Acquired arm → Active with no streamer: the test publishes the targets itself."""
    arm._cmd("enable", mode="cartesian")
    return arm._wait_state(lambda s: s.phase == "active", 3.0)


def send(arm, seq, data, client=None, anchor=False):
    node = arm._node
    arm._target_pub.put(client_wire.encode_target(
        "cartesian", client or node.client_id, seq, time.monotonic_ns(), data, anchor))


def refused_after(arm, before, n=1):
    return wait_until(lambda: (s := arm.state()).refused >= before + n and s, 2.0,
                      f"{n} more refused targets")


def test_guard_refuses_far_foreign_and_out_of_order_targets(twin):
    with twin.node.arm(ARM) as arm:
        state = enable_raw(arm)
        start, refused = np.array(state.target), state.refused
        send(arm, 10_001, start + [0.0, 0.0, 0.01, 0, 0, 0, 0])  # accepted
        wait_until(lambda: arm.state().seq_accepted == 10_001, 2.0, "an accepted target")
        send(arm, 10_002, start + [0.2, 0.0, 0.0, 0, 0, 0, 0])  # step 0.2 m
        refused = refused_after(arm, refused).refused
        send(arm, 10_003, start, client=arm._node.client_id + 1)  # not the holder
        refused = refused_after(arm, refused).refused
        send(arm, 10_000, start)  # out of order
        state = refused_after(arm, refused)
        assert state.seq_accepted == 10_001 and state.accepted == 1
        arm._cmd("stop")


def test_raw_targets_that_outrun_the_budget_sit_in_lead_refusal(twin):
    with twin.node.arm(ARM) as arm:
        state = enable_raw(arm)
        start, refused = np.array(state.target), state.refused
        seq = 20_000
        # 5 mm per message at 50 Hz: 0.25 m/s, past the 0.173 m/s budget, for 0.8 s: the lead
        # passes 0.05 m however closely the arm tracks (0.12 m in 0.48 s did not, once the
        # twin kept real time on a slow host: 5 refusals)
        for i in range(1, 76):
            seq += 1
            send(arm, seq, start + [0.0, 0.0, min(0.005 * i, 0.2), 0, 0, 0, 0])
            time.sleep(0.02)
        state = arm.state()
        assert state.refused - refused > 5  # lead refusals, not step ones: each step is 5 mm
        assert np.linalg.norm(np.array(state.target[:3]) - state.position) <= 0.05 + 0.01
        arm._cmd("stop")


def test_watchdogs_hold_after_200_ms_and_stop_after_2_s(twin):
    with twin.node.arm(ARM) as arm:
        state = enable_raw(arm)
        assert not state.holding
        wait_until(lambda: arm.state().holding, 1.0, "the holding flag")
        state = wait_until(lambda: (s := arm.state()).phase == "idle" and s, 3.5, "the stop")
        assert state.holder == arm._node.client_id  # stopped, the lease kept


def test_lost_lease_stops_the_session_and_clears_the_holder(twin):
    other = franka_node.Node(twin.endpoint)
    arm = other.arm(ARM)
    arm.acquire()
    arm.cartesian_targets()
    observer = twin.node.arm(ARM)
    wait_until(lambda: observer.state().phase == "active", 3.0, "the other client's session")
    other._abandon()  # as if its process died: no verbs, the session (and token) gone
    state = wait_until(lambda: (s := observer.state()).phase == "idle" and s.holder == 0 and s,
                       5.0, "the node to notice the lost lease")
    assert state.holder == 0
    with observer:  # the arm is free again
        wait_until(lambda: observer.state().holder == twin.node.client_id, 1.0, "the new holder")


def test_twin_state_reset_and_camera_on_the_bus(twin):
    seen = {}
    for key, cls in ((twin.keys.twin_state, TwinState), (twin.keys.camera("color"), Frame),
                     (twin.keys.camera("depth"), Frame), (twin.keys.camera("info"), CameraInfo)):
        twin.bus.subscribe(key, cls, lambda msg, k: seen.__setitem__(k, msg))
    wait_until(lambda: len(seen) == 4, 10.0, "twin state, color, depth and info")
    color, depth = seen[twin.keys.camera("color")], seen[twin.keys.camera("depth")]
    assert (color.encoding, color.width, color.height) == ("jpeg", 640, 480)
    assert color.data[:2] == b"\xff\xd8" and color.t_device_ms > 0
    assert depth.encoding == "z16" and len(depth.data) == 640 * 480 * 2
    assert depth.depth_scale_m == 0.001
    assert seen[twin.keys.camera("info")].fx == pytest.approx(376.7, abs=1)
    with twin.node.arm(ARM) as arm, arm.cartesian_targets() as t:
        t.move_by([0.0, 0.05, 0.0])
        t.wait(timeout=10)
        reply = twin_reset(twin, {"episode_id": "ep-7", "seed": 11})
        assert reply == {"ok": True, "task": "pick_place_cube",
                         "instruction": "put the red cube in the bowl"}
        state = wait_until(lambda: (s := seen[twin.keys.twin_state]).episode_id == "ep-7" and s,
                           3.0, "the reset's twin state")
        assert state.task == "pick_place_cube" and not state.success
        from sim_twin.tasks import TASKS
        layout = TASKS["pick_place_cube"].layout(11)
        assert np.allclose(state.objects["red_cube"][:2], layout["red_cube"][:2], atol=0.005)
        # The session survives the reset: the guard steps from the arm's new pose.
        home = arm.state().position.copy()
        t.move_to(np.r_[home + [0.0, 0.0, 0.03]])
        assert t.wait(timeout=10).position[2] == pytest.approx(home[2] + 0.03, abs=0.006)
    assert twin_reset(twin, {"episode_id": "x", "seed": 1, "task": "nope"})["ok"] is False


def twin_reset(twin, body):
    replies = twin.anchor.get(twin.keys.twin_reset, payload=json.dumps(body), timeout=5.0)
    for reply in replies:
        return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("no reply from the twin's reset queryable")


def test_a_port_in_use_is_one_clear_error(twin):
    result = subprocess.run([sys.executable, "-m", "sim_twin.serve", "--config", str(twin.config)],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 4
    errors = [line for line in result.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "already in use" in errors[0], result.stderr


def test_expert_worker_acts_for_the_instructed_episode(twin):
    from agent.bus.messages import Action, Instruction
    actions = []
    twin.bus.subscribe(twin.keys.action, Action, lambda msg, k: actions.append(msg))
    healthy = threading.Event()
    sub = twin.anchor.liveliness().declare_subscriber(twin.keys.health("policy"),
                                                      lambda s: healthy.set(), history=True)
    proc = subprocess.Popen([sys.executable, "-m", "sim_twin.expert_worker", "--config",
                             str(twin.config)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert healthy.wait(20), "the expert worker never became healthy"
        assert twin_reset(twin, {"episode_id": "ep-expert", "seed": 4})["ok"]
        time.sleep(0.5)
        assert actions == []  # nothing before an instruction
        twin.bus.publish(twin.keys.instruction, Instruction(
            seq=1, episode_id="ep-expert", text="put the red cube in the bowl",
            t_wall_ns=time.time_ns()))
        wait_until(lambda: len(actions) >= 3, 5.0, "three expert actions")
        a = actions[-1]
        assert a.source == "expert" and a.episode_id == "ep-expert" and len(a.delta) == 7
        assert a.frame_seq > 0 and np.linalg.norm(a.delta[:3]) <= 0.03 + 1e-9
        period = (actions[-1].t_ready_mono_ns - actions[-2].t_ready_mono_ns) * 1e-9
        assert period == pytest.approx(0.2, abs=0.08)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0, proc.stderr.read()
        sub.undeclare()
