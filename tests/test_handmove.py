"""`policy.hand: move`: the action's hand as the trace's MOVE names it."""

from types import SimpleNamespace

import pytest

from agent.reasoner.handmove import CLOSED, OPEN, hand_from_move, named_hand


@pytest.mark.parametrize("move, hand", [
    ("move right, close gripper", CLOSED),
    ("close gripper", CLOSED),
    ("move up, open gripper", OPEN),
    ("move forward left down, rotate clockwise, close gripper.", CLOSED),
    ("move down", None),
    ("stop", None),
    ("", None),
    (None, None),
    ("close gripper, open gripper", None),   # both: no label says that; leave it to the policy
    ("move close gripper", None),            # not a part of its own
])
def test_the_hand_move_names(move, hand):
    assert named_hand(move) == hand


def test_only_the_hand_is_set():
    delta = (0.01, -0.02, 0.03, 0.001, 0.002, 0.003, 0.996)
    assert hand_from_move(delta, "move right, close gripper") == delta[:6] + (0.0,)
    assert hand_from_move((0.0,) * 6 + (0.1,), "open gripper")[6] == 1.0
    assert hand_from_move(delta, "move right") == delta
    with pytest.raises(ValueError, match="7 values"):
        hand_from_move(delta[:6], "close gripper")


def test_the_run_config_takes_policy_or_move(tmp_path):
    from agent.config import PolicyConfig, load_config
    from agent.configload import ConfigError
    from agent.evaluation.plan import EvalSettings, Job, write_job_config
    assert PolicyConfig().hand == "policy"   # as decoded unless asked for
    job = Job("fast", "twin-object", "twin-object/cube_bowl", 1, 0)
    cfg = load_config(write_job_config(job, EvalSettings(checkpoint="tiny", hand="move"),
                                       tmp_path / "a"))
    assert cfg.policy.hand == "move"
    bad = tmp_path / "bad.yaml"
    bad.write_text((tmp_path / "a" / "config.yaml").read_text().replace("hand: move",
                                                                          "hand: closed"))
    with pytest.raises(ConfigError, match="policy.hand"):
        load_config(bad)


class FakeReasoner:
    """A stand-in for the model (named as such): every decision's MOVE says `move`, every
    decoded action opens the hand."""

    proprio_dims, position_only = 0, False

    def __init__(self, move):
        self.move = move

    def decide(self, rgb224, instruction, t, proprio=None):
        return (0.01, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0), SimpleNamespace(stats=[])

    def step_text(self, decision, tag):
        from agent.reasoner import ecot
        return self.move if tag == ecot.MOVE else None

    def policy_text(self, decision):
        return f"MOVE: {self.move} ACTION:"


@pytest.mark.parametrize("hand, move, want", [("move", "move down, close gripper", 0.0),
                                              ("move", "move down", 1.0),
                                              ("policy", "move down, close gripper", 1.0)])
def test_the_worker_publishes_the_hand_move_names(hand, move, want, tmp_path):
    """PolicyLoop's step, in process, on a real frame: the published action's hand."""
    import io

    import numpy as np
    from PIL import Image

    from agent.bus.keys import Keys
    from agent.bus.messages import Action, Frame, Instruction, now_ns
    from agent.config import load_config
    from agent.reasoner.worker import PolicyLoop
    from agent_harness import write_config
    cfg = load_config(write_config(tmp_path, policy={"kind": "reasoner", "model": "tiny",
                                                     "hand": hand}))
    published = []
    bus = SimpleNamespace(publish=lambda key, msg, **kw: published.append(msg))
    ctx = SimpleNamespace(cfg=cfg, bus=bus, keys=Keys(cfg.robot, cfg.camera.name))
    loop = PolicyLoop(ctx, FakeReasoner(move))
    buf = io.BytesIO()
    Image.fromarray(np.full((480, 640, 3), 90, np.uint8)).save(buf, format="JPEG")
    mono, wall = now_ns()
    loop._infer(Frame(1, "front", mono, wall, 640, 480, "jpeg", buf.getvalue()),
                Instruction(1, "ep1", "Pick up the red cube", wall, True))
    action = next(m for m in published if isinstance(m, Action))
    assert action.delta[6] == want and action.delta[:3] == (0.01, 0.0, -0.02)
    assert loop.hands_set == (want == 0.0)


def test_a_decision_s_move_text_is_its_trace_s(tmp_path):
    """Reasoner.step_text reads the MOVE the action was conditioned on (a tiny random model)."""
    pytest.importorskip("torch")
    import numpy as np

    from agent.reasoner import ecot
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    r = build_reasoner(ReasonerSpec(model="tiny", cache_dir=str(tmp_path), mode="ecot"))
    try:
        _, d = r.decide(np.zeros((224, 224, 3), np.uint8), "Pick up the red cube", 0)
        move = r.step_text(d, ecot.MOVE)
        assert move is not None and f"MOVE: {move}" in " ".join(r.policy_text(d).split())
        assert r.step_text(d, "NOT A TAG:") is None
    finally:
        r.close()
