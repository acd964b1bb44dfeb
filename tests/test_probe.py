"""The linear probe of each image token's grid place (`agent.training.probe`)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner.models.twin import TwinConfig, TwinPolicy, preprocess  # noqa: E402
from agent.training.probe import grid_probe  # noqa: E402

SMALL = dict(vocab_size=512, hidden=64, layers=1, heads=1, intermediate=128,
             vision_stem="conv", patch_px=32)


def _frames(n: int) -> torch.Tensor:
    rng = np.random.default_rng(0)
    return torch.cat([preprocess(rng.integers(0, 255, (224, 224, 3), dtype=np.uint8))
                      for _ in range(n)])


def test_a_tower_without_its_positions_says_nothing_of_the_place_and_image_pos_says_it_all():
    torch.manual_seed(0)
    model = TwinPolicy(TwinConfig(**SMALL, image_pos=True)).eval()
    with torch.no_grad():
        model.vision.pos.zero_()                 # the place is gone from the tower's input
    res = grid_probe(model, _frames(8))
    assert res["chance_cells"] == pytest.approx(12 / 7, abs=1e-3)
    assert res["tower"]["col_cells"] > 0.8 * res["chance_cells"]   # noise images: no place
    assert res["decoder_input"]["col_cells"] < 0.25                # the grid embedding: all of it
    assert res["decoder_input"]["row_cells"] < 0.25


def test_the_tower_s_learned_positions_are_read_when_the_images_carry_nothing():
    torch.manual_seed(0)
    model = TwinPolicy(TwinConfig(**SMALL)).eval()
    flat = torch.zeros(6, 3, 224, 224)           # identical frames: only the positions differ
    res = grid_probe(model, flat)
    assert res["tower"]["col_cells"] < 0.25 and res["decoder_input"]["row_cells"] < 0.25
    with pytest.raises(ValueError, match="at least 2 frames"):
        grid_probe(model, flat[:1])
