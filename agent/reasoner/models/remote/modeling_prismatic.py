"""OpenVLA-layout model for tiny test checkpoints: vision_backbone -> projector -> language_model,
the attribute names of OpenVLA's PrismaticForConditionalGeneration (a ViT stands in for the fused
DINOv2 + SigLIP featurizer)."""

import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedModel

from .configuration_prismatic import OpenVLAConfig


class TinyFeaturizer(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        n = (cfg.image_sizes[0] // cfg.patch_px) ** 2
        self.patch = nn.Conv2d(3, cfg.vision_width, cfg.patch_px, stride=cfg.patch_px)
        self.pos = nn.Parameter(torch.zeros(1, n, cfg.vision_width))
        layer = nn.TransformerEncoderLayer(cfg.vision_width, cfg.vision_heads, 4 * cfg.vision_width,
                                           dropout=0.0, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.vision_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.vision_width)

    def forward(self, pixel_values):
        x = self.patch(pixel_values).flatten(2).transpose(1, 2) + self.pos
        return self.norm(self.blocks(x))


class PrismaticVisionBackbone(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.featurizer = TinyFeaturizer(cfg)
        self.embed_dim = cfg.vision_width

    def forward(self, pixel_values):
        return self.featurizer(pixel_values)


class PrismaticProjector(nn.Module):
    def __init__(self, vision_dim, llm_dim):
        super().__init__()
        self.fc1, self.fc2, self.act_fn1 = nn.Linear(vision_dim, llm_dim), nn.Linear(llm_dim, llm_dim), nn.GELU()

    def forward(self, x):
        return self.fc2(self.act_fn1(self.fc1(x)))


class OpenVLAForActionPrediction(PreTrainedModel):
    config_class = OpenVLAConfig
    base_model_prefix = "model"
    _no_split_modules = ["LlamaDecoderLayer"]

    def __init__(self, config):
        super().__init__(config)
        text = LlamaConfig(**config.text_config)
        self.vision_backbone = PrismaticVisionBackbone(config)
        self.projector = PrismaticProjector(config.vision_width, text.hidden_size)
        self.language_model = LlamaForCausalLM(text)
        self.post_init()

    def forward(self, input_ids, pixel_values, attention_mask=None, labels=None, **kwargs):
        emb = self.language_model.get_input_embeddings()(input_ids)
        img = self.projector(self.vision_backbone(pixel_values.to(emb.dtype)))
        embeds = torch.cat([emb[:, :1], img, emb[:, 1:]], dim=1)
        if attention_mask is not None:
            ones = attention_mask.new_ones(attention_mask.shape[0], img.shape[1])
            attention_mask = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], dim=1)
        if labels is not None:
            ignore = labels.new_full((labels.shape[0], img.shape[1]), -100)
            labels = torch.cat([labels[:, :1], ignore, labels[:, 1:]], dim=1)
        return self.language_model(inputs_embeds=embeds, attention_mask=attention_mask, labels=labels)
