"""The twin policy (trainable, saveable) and the tiny checkpoints of both layouts."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner import corpus, ecot  # noqa: E402
from agent.reasoner.checkpoints import tiny_checkpoint  # noqa: E402
from agent.reasoner.models.load import load_policy  # noqa: E402


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.getbasetemp() / "reasoner-ckpt"


@pytest.mark.parametrize("stem,patch_px,n_img", [("patch", 28, 64), ("conv", 32, 49)])
def test_twin_trains_saves_and_loads(tmp_path, stem, patch_px, n_img):
    from agent.reasoner.models.twin import TwinConfig, TwinPolicy, preprocess
    from agent.reasoner.tokenizer import build_tokenizer
    torch.manual_seed(0)
    tok = build_tokenizer()
    model = TwinPolicy(TwinConfig(vocab_size=len(tok), vision_stem=stem, patch_px=patch_px))
    text = ecot.prompt_text("put the carrot in the pot") + " " + corpus.BRIDGE_EXAMPLE
    ids = torch.tensor([[tok.bos_token_id] + tok.encode(text, add_special_tokens=False)])
    pix = preprocess(np.zeros((224, 224, 3), np.uint8))
    out = model(input_ids=ids, pixel_values=pix, labels=ids)
    assert out.logits.shape == (1, ids.shape[1] + n_img, len(tok))
    out.loss.backward()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = out.loss.item()
    for _ in range(3):
        opt.step()
        opt.zero_grad()
        loss = model(input_ids=ids, pixel_values=pix, labels=ids).loss
        loss.backward()
    assert loss.item() < first
    model.eval().save(tmp_path / "twin", tokenizer=tok, stats=None)
    size_mb = sum(f.stat().st_size for f in (tmp_path / "twin").rglob("*") if f.is_file()) / 1e6
    assert size_mb <= 30
    again = TwinPolicy.load(tmp_path / "twin")
    assert again.cfg.vision_stem == stem
    with torch.no_grad():
        a = model(input_ids=ids, pixel_values=pix).logits
        b = again(input_ids=ids, pixel_values=pix).logits
    assert torch.allclose(a, b, atol=1e-5)


def test_twin_config_names_the_fix():
    from agent.reasoner.models.twin import TwinConfig
    with pytest.raises(ValueError, match="set patch_px to 32"):
        TwinConfig(vision_stem="conv")
    with pytest.raises(ValueError, match="one of"):
        TwinConfig(vision_stem="resnet")


@pytest.mark.parametrize("layout", ["twin", "openvla"])
def test_tiny_checkpoint_placeholders_match_inserted_image(layout, cache_dir):
    """Placeholder ids resolved in the embedding == the image inserted after BOS (forward)."""
    policy = load_policy(tiny_checkpoint(layout, cache_dir))
    assert policy.layout == layout and policy.num_image_tokens == 64
    assert policy.actions.first_id == 2048 - 256 and policy.stats is not None
    rgb = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    img_ids = policy.encode_image(rgb)
    ids = policy.prefix_ids("put the carrot in the pot", img_ids) + list(policy.tag_ids[ecot.TASK])
    with torch.no_grad():
        via_ids = policy.lm(input_ids=torch.tensor([ids])).logits
        emb = policy.lm.get_input_embeddings()
        text = [i for i in ids if i < emb.table.base_id]
        img = policy.encoder(rgb)[None]
        inner = emb.inner(torch.tensor([text]))
        embeds = torch.cat([inner[:, :1], img, inner[:, 1:]], dim=1)
        via_embeds = policy.lm(inputs_embeds=embeds).logits
    assert torch.allclose(via_ids, via_embeds, atol=1e-5)


def test_resolve_model_names(cache_dir, monkeypatch, tmp_path):
    from agent.reasoner.checkpoints import resolve_model
    monkeypatch.setenv("ECOT_TWIN_CHECKPOINT", str(tmp_path / "none"))
    assert resolve_model("tiny", cache_dir) == resolve_model("twin", cache_dir)
    with pytest.raises(FileNotFoundError, match="policy.model"):
        resolve_model(str(tmp_path / "missing"))
