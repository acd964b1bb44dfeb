"""The reasoning worker as a process on real Zenoh (loopback), with a tiny random twin."""

import io
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent_harness import ROOT, write_config  # noqa: E402

from agent.bus.keys import Keys  # noqa: E402
from agent.bus.messages import Action, Frame, Instruction, Trace, now_ns  # noqa: E402
from agent.bus.session import Bus, open_session  # noqa: E402
from agent.config import load_config  # noqa: E402
from agent.reasoner import ecot  # noqa: E402
from agent.reasoner.checkpoints import tiny_checkpoint  # noqa: E402


def jpeg(t: int) -> bytes:
    from PIL import Image
    img = np.full((480, 640, 3), 90, np.uint8)
    img[200:260, 100 + 5 * t:160 + 5 * t] = (220, 40, 40)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=85)
    return buf.getvalue()


class WorkerProcess:
    """The reasoning worker as a subprocess; on exit SIGTERMed, its output in `.out`."""

    def __init__(self, config_path, stop: threading.Event):
        self.path, self.stop, self.out = config_path, stop, ""

    def __enter__(self):
        self.proc = subprocess.Popen([sys.executable, "-m", "agent.reasoner.worker", "--config",
                                      str(self.path)], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.proc.send_signal(signal.SIGTERM)
        self.out, _ = self.proc.communicate(timeout=60)
        if exc[0] is not None:  # a failed check: show what the worker said (pytest captures it)
            print(f"--- the worker's output ---\n{self.out[-4000:]}", file=sys.stderr)
        return False

    @property
    def returncode(self):
        return self.proc.returncode


def worker_config(tmp_path, tmp_path_factory, kind: str, **policy):
    """The reasoning worker's run config on a tiny random `kind` checkpoint: path, cfg, keys."""
    ckpt = tiny_checkpoint(kind, tmp_path_factory.getbasetemp() / "reasoner-ckpt")
    path = write_config(tmp_path, policy={"kind": "reasoner", "model": str(ckpt), **policy})
    cfg = load_config(path)
    return path, cfg, Keys(cfg.robot, cfg.camera.name)


def wait_for(cond, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not cond():
        time.sleep(0.1)


def test_worker_publishes_actions_and_traces(tmp_path, tmp_path_factory):
    path, cfg, keys = worker_config(tmp_path, tmp_path_factory, "twin", mode="fast-async",
                                    rate_hz=4.0, action_ttl_s=2.0)
    actions, traces = [], []
    with open_session(cfg.bus, listen_anchor=True) as session:
        bus = Bus(session)
        bus.subscribe(keys.action, Action, lambda m, k: actions.append((time.monotonic(), m)))
        bus.subscribe(keys.trace, Trace, lambda m, k: traces.append(m))
        published, stop = {}, threading.Event()

        def camera():
            seq = 0
            while not stop.wait(0.05):  # 20 fps: most frames must be dropped, none queued
                seq += 1
                mono, wall = now_ns()
                published[seq] = mono
                bus.publish(keys.camera("color"), Frame(seq, "front", mono, wall, 640, 480, "jpeg",
                                                         jpeg(seq % 40)), drop=True)

        cam = threading.Thread(target=camera, daemon=True)
        with WorkerProcess(path, stop) as proc:
            # The worker's start (torch, transformers, the model) took 48 s on 2 cores shared
            # with a recorder's two workers; the first action comes after it.
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not actions:
                bus.publish(keys.instruction, Instruction(1, "ep1", "Put the carrot in the pot",
                                                          time.time_ns(), True))
                if not cam.is_alive():
                    cam.start()
                time.sleep(0.5)
            assert actions, "no action within 120 s"
            wait_for(lambda: len(actions) >= 5, 30)
            n_before = len(traces)
            bus.publish(keys.instruction, Instruction(2, "ep2", "Open the drawer", time.time_ns(), True))
            wait_for(lambda: any(t.episode_id == "ep2" for t in traces[n_before:]), 30)
        bus.close()
    out = proc.out
    assert proc.returncode == 0, out
    seqs = [a.seq for _, a in actions]
    assert seqs == sorted(seqs) and len(actions) >= 4
    for _, a in actions:
        assert len(a.delta) == 7 and 0.0 <= a.delta[6] <= 1.0
        assert all(abs(x) < 0.5 for x in a.delta[:6])
        assert a.source == "fast-async" and a.ttl_s == 2.0 and a.infer_ms > 0
        assert a.t_capture_mono_ns == published[a.frame_seq]
        assert a.t_capture_mono_ns <= a.t_start_mono_ns < a.t_ready_mono_ns
    times = [t for t, _ in actions[1:]]
    assert (len(times) - 1) / (times[-1] - times[0]) <= 4.0 * 1.25  # at most rate_hz
    frame_seqs = [a.frame_seq for _, a in actions]
    assert frame_seqs[-1] - frame_seqs[0] > len(frame_seqs)  # newest frames, stale ones dropped
    tr = traces[0]
    assert [s["tag"] for s in tr.steps] == list(ecot.BRIDGE_ORDER)  # first step: whole trace
    assert {"tokens_generated", "tokens_processed", "ms", "cache_hit_tokens", "text"} <= set(tr.steps[0])
    assert [s["tag"] for s in traces[2].steps] == [ecot.ACTION]  # then: the action request only
    assert tr.text.startswith("TASK:") and tr.text.endswith("ACTION:")
    after = [t for t in traces[n_before:] if t.episode_id == "ep2"]
    assert after and len(after[0].steps) == len(ecot.BRIDGE_ORDER)  # reset: cache cleared


def test_a_policy_that_takes_the_arm_state_waits_for_the_executor(tmp_path, tmp_path_factory):
    """A policy with proprioception acts only on frames with an arm state reported near their
    capture (the executor's status): none while the executor is silent, then actions. With
    `policy.rotation: hold` each action's rotation is the step from the reported (tilted)
    orientation back to the ready pose's, whatever the random policy decoded."""
    from agent.bus.messages import ExecutorStatus
    from agent.reasoner.orientation import READY_XYZW, hold_step
    from safety.rotation import compose_rotvec
    tilted = tuple(compose_rotvec(READY_XYZW, (0.05, -0.2, 0.0)))
    path, cfg, keys = worker_config(tmp_path, tmp_path_factory, "twin-proprio", mode="fast",
                                    rate_hz=4.0, action_ttl_s=2.0, rotation="hold")
    actions = []
    with open_session(cfg.bus, listen_anchor=True) as session:
        bus = Bus(session)
        bus.subscribe(keys.action, Action, lambda m, k: actions.append(m))
        stop, reporting = threading.Event(), threading.Event()

        def feed():
            seq = 0
            while not stop.wait(0.1):
                seq += 1
                mono, wall = now_ns()
                bus.publish(keys.camera("color"), Frame(seq, "front", mono, wall, 640, 480, "jpeg",
                                                         jpeg(seq % 40)), drop=True)
                bus.publish(keys.instruction, Instruction(1, "ep1", "Pick up the red cube",
                                                          time.time_ns(), seq == 1))
                if reporting.is_set():
                    bus.publish(keys.executor_status, ExecutorStatus(
                        mono, wall, "holding", True, "", "ep1", 0, seq, 0, 0, 0,
                        ee_pose=(0.45, 0.0, 0.2, *tilted), gripper_width_m=0.08))

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        with WorkerProcess(path, stop) as proc:
            wait_for(lambda: any(r.ok for r in session.liveliness().get(
                keys.health("policy"), timeout=0.5)), 90)  # loaded and subscribed
            time.sleep(3)  # ~30 frames, and no arm state
            silent = len(actions)
            reporting.set()
            wait_for(lambda: len(actions) >= silent + 3, 60)
            fed = len(actions)  # decided while the executor reported (later: no turn, stale)
        bus.close()
    out = proc.out
    assert proc.returncode == 0, out
    assert silent == 0, out
    assert len(actions) >= 3, out
    assert "no arm state within 250 ms" in out
    assert all(len(a.delta) == 7 for a in actions)
    assert "orientation is held (policy.rotation hold)" in out
    step = hold_step(tilted)  # 0.206 rad of tilt: the capped step back
    assert all(np.allclose(a.delta[3:6], step, atol=1e-9) for a in actions[:fed]), \
        [a.delta for a in actions]


def test_with_settle_s_each_frame_is_captured_after_the_arm_moved_on_the_last_action(
        tmp_path, tmp_path_factory):
    """`policy.settle_s`: the worker acts on a frame captured at least that long after it
    published its previous action (the arm has moved on it), not on the newest frame at once;
    so at a rate far above what the settle allows, actions come no faster than one a settle."""
    settle_s = 0.3
    path, cfg, keys = worker_config(tmp_path, tmp_path_factory, "twin", mode="fast-async",
                                    rate_hz=20.0, action_ttl_s=2.0, settle_s=settle_s)
    actions = []
    with open_session(cfg.bus, listen_anchor=True) as session:
        bus = Bus(session)
        bus.subscribe(keys.action, Action, lambda m, k: actions.append(m))
        stop = threading.Event()

        def feed():
            seq = 0
            while not stop.wait(0.02):  # 50 fps
                seq += 1
                mono, wall = now_ns()
                bus.publish(keys.camera("color"), Frame(seq, "front", mono, wall, 640, 480, "jpeg",
                                                         jpeg(seq % 40)), drop=True)
                if seq % 10 == 1:
                    bus.publish(keys.instruction, Instruction(1, "ep1", "Pick up the red cube",
                                                              time.time_ns(), seq == 1))

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        with WorkerProcess(path, stop) as proc:
            wait_for(lambda: len(actions) >= 8, 120)
        bus.close()
    assert proc.returncode == 0, proc.out
    assert len(actions) >= 8, proc.out
    for prev, a in zip(actions, actions[1:]):
        assert a.t_capture_mono_ns >= prev.t_ready_mono_ns + settle_s * 1e9, (prev, a)
    span_s = (actions[-1].t_ready_mono_ns - actions[1].t_ready_mono_ns) / 1e9
    assert span_s >= (len(actions) - 2) * settle_s
