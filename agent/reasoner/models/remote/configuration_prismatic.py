"""OpenVLA-layout configuration for tiny test checkpoints (fields named as in OpenVLA's)."""

from transformers import PretrainedConfig


class OpenVLAConfig(PretrainedConfig):
    model_type = "openvla"

    def __init__(self, vision_backbone_id="tiny-vit", llm_backbone_id="tiny-llama",
                 image_sizes=(224,), patch_px=28, vision_width=192, vision_layers=2,
                 vision_heads=3, text_config=None, n_action_bins=256, norm_stats=None,
                 pad_to_multiple_of=64, **kwargs):
        self.vision_backbone_id, self.llm_backbone_id = vision_backbone_id, llm_backbone_id
        self.image_sizes, self.patch_px = list(image_sizes), patch_px
        self.vision_width, self.vision_layers, self.vision_heads = vision_width, vision_layers, vision_heads
        self.text_config = dict(text_config or {})
        self.n_action_bins, self.norm_stats = n_action_bins, norm_stats
        self.pad_to_multiple_of = pad_to_multiple_of
        super().__init__(**kwargs)
