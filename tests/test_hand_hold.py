"""agent/reasoner/handhold.py: a changed hand kept for `policy.hand_hold_steps` steps."""

import pytest

from agent.reasoner.handhold import MAX_HOLD_STEPS, HandHold

OPEN, CLOSED = 1.0, 0.0


def act(hand, dx=0.01):
    return (dx, 0.0, -0.01, 0.0, 0.0, 0.0, hand)


def hands(hold, decoded):
    return [hold.apply(act(h))[6] for h in decoded]


def test_off_is_each_steps_hand_as_decoded():
    flips = [OPEN, CLOSED, OPEN, CLOSED, OPEN]
    assert hands(HandHold(0), flips) == flips
    assert hands(HandHold(1), flips) == flips


def test_a_close_is_kept_for_the_steps_after_it_then_the_policy_decides_again():
    # the twin's up/down cycle: the stage head flips the hand every step
    got = hands(HandHold(3), [OPEN, CLOSED, OPEN, OPEN, OPEN, CLOSED])
    assert got == [OPEN, CLOSED, CLOSED, CLOSED, OPEN, OPEN]  # and the reopening is held too


def test_an_open_is_kept_as_a_close_is():
    got = hands(HandHold(4), [CLOSED, CLOSED, OPEN, CLOSED, CLOSED, CLOSED, CLOSED])
    assert got == [CLOSED, CLOSED, OPEN, OPEN, OPEN, OPEN, CLOSED]


def test_only_the_hand_is_held_the_motion_is_the_policys():
    h = HandHold(3)
    h.apply(act(OPEN))
    h.apply(act(CLOSED))
    out = h.apply(act(OPEN, dx=-0.02))
    assert out[:6] == (-0.02, 0.0, -0.01, 0.0, 0.0, 0.0) and out[6] == CLOSED
    assert h.held_steps == 1


def test_the_held_value_is_the_changing_steps_own():
    h = HandHold(3)
    h.apply(act(0.9))
    assert h.apply(act(0.1))[6] == 0.1
    assert h.apply(act(0.8))[6] == 0.1   # held at the value the change was made with
    assert h.apply(act(0.3))[6] == 0.3   # the same side: as decoded


def test_agreeing_steps_count_down_the_hold_too():
    got = hands(HandHold(3), [OPEN, CLOSED, CLOSED, CLOSED, OPEN])
    assert got == [OPEN, CLOSED, CLOSED, CLOSED, OPEN]


def test_reset_forgets_the_hand_and_the_count():
    h = HandHold(5)
    hands(h, [OPEN, CLOSED, OPEN])
    assert h.held_steps == 1
    h.reset()
    assert h.held_steps == 0
    assert hands(h, [OPEN, CLOSED]) == [OPEN, CLOSED]  # the first step sets, the change is free


@pytest.mark.parametrize("steps", [-1, MAX_HOLD_STEPS + 1])
def test_bad_settings_are_refused(steps):
    with pytest.raises(ValueError, match="hold_steps"):
        HandHold(steps)


def test_an_action_of_the_wrong_length_is_refused():
    with pytest.raises(ValueError, match="7 values"):
        HandHold(3).apply((0.0,) * 6)


def test_the_run_config_and_the_loop_check_the_range():
    from agent.config import PolicyConfig
    from agent.configload import ConfigError
    from agent.reasoner.runtime import ReasonerSpec
    from sim_twin.relabel import PolicySpec
    assert PolicyConfig().hand_hold_steps == 0 and ReasonerSpec(model="twin").hand_hold_steps == 0
    with pytest.raises(ConfigError, match="policy.hand_hold_steps"):
        PolicyConfig(hand_hold_steps=MAX_HOLD_STEPS + 1)
    with pytest.raises(ValueError, match="--hand-hold-steps"):
        PolicySpec("ckpt", hand_hold_steps=-1)


def test_build_reasoner_holds_the_decided_hand_and_reset_clears_it(tmp_path):
    pytest.importorskip("torch")
    import numpy as np
    from agent.reasoner.checkpoints import tiny_checkpoint
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    ckpt = tiny_checkpoint("twin", tmp_path / "ckpt")
    r = build_reasoner(ReasonerSpec(model=str(ckpt), mode="ecot", hand_hold_steps=4))
    try:
        assert r.hand_hold.hold_steps == 4
        r.hand_hold.apply(act(OPEN))
        r.hand_hold.apply(act(CLOSED))  # a close just made: the next decided hands are closed
        rgb = np.zeros((224, 224, 3), np.uint8)
        for t in range(3):
            delta, _ = r.decide(rgb, "pick up the cube", t)
            assert delta[6] <= 0.5, delta
        r.reset()
        assert r.hand_hold.held_steps == 0 and r.hand_hold._open is None
    finally:
        r.close()


def test_the_hold_is_torch_free():
    from torchfree import torch_free_error
    assert torch_free_error("agent.reasoner.handhold") == ""
