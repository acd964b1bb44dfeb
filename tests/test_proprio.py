"""Proprioception for the twin policy: the arm's state (TCP x, y, z, the hand's opening) enters
the decoder as one embedding after the image's, from training through the reasoner's engines."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner.checkpoints import tiny_checkpoint  # noqa: E402
from agent.reasoner.models.twin import TwinConfig, TwinPolicy, preprocess  # noqa: E402
from agent.reasoner.proprio import StateHistory, gripper_open01, proprio_from  # noqa: E402

PROPRIO = {"proprio_dims": 4, "proprio_mean": (0.45, 0.0, 0.2, 0.7),
           "proprio_std": (0.1, 0.15, 0.1, 0.25)}


def test_the_state_is_one_more_decoder_input_and_round_trips(tmp_path):
    torch.manual_seed(0)
    model = TwinPolicy(TwinConfig(vocab_size=512, hidden=64, layers=1, heads=1,
                                  intermediate=128, **PROPRIO)).eval()
    assert model.cfg.num_patch_tokens == 64 and model.cfg.num_image_tokens == 65
    pix = preprocess(np.full((224, 224, 3), 90, np.uint8))
    with torch.no_grad():
        a = model.image_embeds(pix, torch.tensor([[0.45, 0.0, 0.2, 1.0]]))
        b = model.image_embeds(pix, torch.tensor([[0.45, 0.0, 0.05, 1.0]]))  # 15 cm lower
        with pytest.raises(ValueError, match="arm's state"):
            model.image_embeds(pix)
    assert a.shape == (1, 65, 64)
    assert torch.equal(a[:, :64], b[:, :64]) and not torch.allclose(a[:, 64], b[:, 64])
    ids = torch.tensor([[1, 5, 6, 7]])
    logits = model(ids, pix, proprio=torch.tensor([[0.45, 0.0, 0.2, 1.0]])).logits
    assert logits.shape == (1, 4 + 65, 512)
    model.save(tmp_path / "ckpt")
    again = TwinPolicy.load(tmp_path / "ckpt")
    assert again.cfg.proprio_mean == PROPRIO["proprio_mean"]  # a JSON list back to a tuple
    with torch.no_grad():
        assert torch.allclose(again.image_embeds(pix, torch.tensor([[0.45, 0.0, 0.2, 1.0]])), a)


@pytest.mark.parametrize("bad,match", [({"proprio_dims": 3}, "0 \\(none\\) or 4"),
                                       ({"proprio_dims": 4}, "proprio_mean and proprio_std"),
                                       ({**PROPRIO, "proprio_std": (0.1, 0.0, 0.1, 0.2)},
                                        "std > 0")])
def test_a_bad_proprio_config_is_refused_by_name(bad, match):
    with pytest.raises(ValueError, match=match):
        TwinConfig(**bad)


def test_the_reasoner_gives_the_state_to_the_policy(tmp_path):
    """A policy that takes the state acts on it (ecot and fast-async alike on the transformers
    engine), and refuses a step without it by name; a policy that does not ignores none."""
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    ckpt = tiny_checkpoint("twin-proprio", tmp_path)
    rgb = np.full((224, 224, 3), 90, np.uint8)
    for mode in ("ecot", "fast-async"):
        r = build_reasoner(ReasonerSpec(model=str(ckpt), mode=mode))
        try:
            assert r.proprio_dims == 4 and r.policy.num_image_tokens == 65
            with pytest.raises(ValueError, match="arm's state"):
                r.decide(rgb, "pick up the red cube", 0)
            r.decide(rgb, "pick up the red cube", 0, (0.45, 0.0, 0.2, 1.0))
            # The state's embedding is the frame's last placeholder's.
            table = r.policy.images
            emb = {}
            for z in (0.2, 0.05):
                ids = r.policy.encode_image(rgb, (0.45, 0.0, z, 1.0))
                emb[z] = table.lookup(torch.tensor(ids))
            assert torch.equal(emb[0.2][:64], emb[0.05][:64])
            assert not torch.allclose(emb[0.2][64], emb[0.05][64])
        finally:
            r.close()
    plain = build_reasoner(ReasonerSpec(model=str(tiny_checkpoint("twin", tmp_path)), mode="ecot"))
    try:
        assert plain.proprio_dims == 0
        plain.decide(rgb, "pick up the red cube", 0)
    finally:
        plain.close()


def test_the_state_is_built_from_the_arm_s_reading():
    assert proprio_from((0.4, -0.1, 0.3, 0.0, 0.0, 0.0, 1.0), 0.04) == (0.4, -0.1, 0.3, 0.5)
    assert gripper_open01(0.085) == 1.0 and gripper_open01(-0.001) == 0.0
    for pose, width in (((), 0.04), ((0.4, 0.1, 0.3), float("nan")),
                        ((0.4, float("inf"), 0.3), 0.04)):
        with pytest.raises(ValueError, match="no usable arm state"):
            proprio_from(pose, width)


def test_the_state_nearest_the_frame_is_taken_within_a_gap():
    h = StateHistory(keep=4)
    assert h.at(1_000, 10) is None
    for t, z in ((100, 0.1), (200, 0.2), (300, 0.3)):
        h.put(t, (0.4, 0.0, z, 1.0))
    assert h.at(240, 100) == (0.4, 0.0, 0.2, 1.0)
    assert h.at(260, 100) == (0.4, 0.0, 0.3, 1.0)
    assert h.at(500, 100) is None  # the newest is 200 ns away: the executor went quiet
    for t in (400, 500, 600):
        h.put(t, (0.4, 0.0, t / 1000, 1.0))
    assert h.at(100, 50) is None  # only the newest 4 are kept
