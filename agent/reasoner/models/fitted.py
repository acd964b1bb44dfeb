"""The small heads fitted on recorded labels beside the layout heads (the relation head,
models/relation.py; the stage head, models/stage.py): an MLP from a fixed list of features,
standardised with its training data's mean and spread, saved as one part of a twin checkpoint
with what it was fitted on, and refused at load when this reasoner's features differ."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from .parts import load_part, save_part

HIDDEN = 128


class FittedHead(nn.Module):
    """Subclasses name their part (`FILE`, config.json's `KEY`), `FEATURES`, `OUTPUTS` and the
    command that fits them (`FIT`). `image_from_tcp`: the camera's fit from the same labels
    (`relation.fit_image_axes`), by which a twin-spatial phrase picks its box; None where it
    has none."""
    FILE: str = ""
    KEY: str = ""
    FEATURES: tuple[str, ...] = ()
    OUTPUTS: int = 0
    FIT: str = ""

    def __init__(self, mean=None, std=None, image_from_tcp=None):
        super().__init__()
        self.image_from_tcp = None if image_from_tcp is None else np.asarray(image_from_tcp, float)
        n = len(self.FEATURES)
        self.net = nn.Sequential(nn.Linear(n, HIDDEN), nn.GELU(), nn.Linear(HIDDEN, HIDDEN),
                                 nn.GELU(), nn.Linear(HIDDEN, self.OUTPUTS))
        self.register_buffer("mean", torch.zeros(n) if mean is None else torch.as_tensor(mean))
        self.register_buffer("std", torch.ones(n) if std is None else torch.as_tensor(std))

    def scores(self, x: torch.Tensor) -> torch.Tensor:
        """[B, len(FEATURES)] -> [B, OUTPUTS]."""
        return self.net((x - self.mean) / self.std)

    def save(self, ckpt_dir: str | Path, trained: dict) -> None:
        """Writes the part and its config.json entry (`trained`: what it was fitted on and how
        well it did, for the model card)."""
        axes = None if self.image_from_tcp is None else np.round(self.image_from_tcp, 4).tolist()
        save_part(ckpt_dir, self.FILE, self, self.KEY,
                  {"features": list(self.FEATURES), "hidden": HIDDEN, "image_from_tcp": axes,
                   **trained})

    @classmethod
    def load(cls, ckpt_dir: str | Path):
        """The checkpoint's head, or None where it has none."""
        part = load_part(ckpt_dir, cls.FILE, cls.KEY)
        if part is None:
            return None
        meta, state = part
        if list(meta.get("features", ())) != list(cls.FEATURES) or meta.get("hidden") != HIDDEN:
            raise ValueError(f"{ckpt_dir}: its {cls.KEY} head takes {meta.get('features')} "
                             f"(hidden {meta.get('hidden')}), this reasoner "
                             f"{list(cls.FEATURES)} (hidden {HIDDEN}); refit it with "
                             f"`{cls.FIT}`")
        head = cls(image_from_tcp=meta.get("image_from_tcp"))
        head.load_state_dict(state)
        return head.eval()
