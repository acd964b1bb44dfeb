"""The twin policy's image-grid embedding (`TwinConfig.image_pos`): each image token's place on
the grid, added after the projector, so the decoder can read where a patch is (its rotary
positions do not put that in an attended token's value)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner.models.twin import TwinConfig, TwinPolicy, grid_embedding, preprocess  # noqa: E402

SMALL = dict(vocab_size=512, hidden=64, layers=1, heads=1, intermediate=128)


def test_a_linear_read_of_the_grid_embedding_gives_each_token_s_row_and_column():
    cfg = TwinConfig(**SMALL)
    emb = grid_embedding(cfg)[0].numpy()
    side = cfg.image_size_px // cfg.patch_px
    assert emb.shape == (side * side, 64)
    place = np.array([(k // side, k % side) for k in range(side * side)], float)
    x = np.c_[emb, np.ones(len(emb))]
    w, *_ = np.linalg.lstsq(x, place, rcond=None)
    assert np.abs(x @ w - place).max() < 0.25   # to a quarter of a cell, from the embedding alone
    assert len({tuple(np.round(r, 6)) for r in emb}) == side * side


def test_the_embedding_is_added_after_the_projector_and_round_trips(tmp_path):
    torch.manual_seed(0)
    model = TwinPolicy(TwinConfig(**SMALL, image_pos=True)).eval()
    pix = preprocess(np.full((224, 224, 3), 90, np.uint8))
    with torch.no_grad():
        plain = model.projector(model.vision(pix))
        emb = model.image_embeds(pix)
    assert torch.allclose(emb - plain, model.image_pos.expand_as(emb), atol=1e-6)
    model.save(tmp_path / "ckpt")
    again = TwinPolicy.load(tmp_path / "ckpt")
    assert again.cfg.image_pos
    with torch.no_grad():
        assert torch.allclose(again.image_embeds(pix), emb)
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["twin"]["image_pos"] = False                 # a checkpoint from before: none
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    assert TwinPolicy.load(tmp_path / "ckpt").image_pos is None
    TwinPolicy(TwinConfig(**SMALL)).save(tmp_path / "without")
    meta = json.loads((tmp_path / "without" / "config.json").read_text())
    meta["twin"]["image_pos"] = True                  # says it has one, has none
    (tmp_path / "without" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="image_pos"):
        TwinPolicy.load(tmp_path / "without")
