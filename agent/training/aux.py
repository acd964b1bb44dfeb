"""Training-only heads on the vision tower's tokens: they make the tower say, in its own
features, where things are, so that the decoder can read positions off an unseen layout rather
than remember each layout's trace. The box, point, extent and near heads are exported with the
checkpoint as its layout heads (`export_heads`); the state head is training-only.

- the box head (`box_weight`): per image token, a linear classifier of which object's VISIBLE
  OBJECTS box covers that patch, or whether the gripper's pixel (GRIPPER POSITION's first point)
  is in it (`data.patch_labels`), 0 for none;
- the point head (`point_weight`): per image token, for each of the box head's classes near it
  (within one patch), where that object's box centre, or the gripper's pixel, is from the
  token's centre, in patches (`data.point_targets`; smooth L1). A class per patch places a
  10 px cube to a 32 px cell, 20 px off as text (docs/training.md); this asks the tower for a
  fraction of a cell, which is what a grasp needs. With it, the extent head (the same
  patches' box half width and height, 0 for the gripper's pixel) and the near head (whether
  each class's point is within a cell: several classes a patch), so that together they write
  VISIBLE OBJECTS and the gripper's pixel (agent/reasoner/models/heads.py);
- the state head (`state_weight`): one linear map from all the image tokens to the TCP's
  position (x, y, z in the base frame, `observation.state`) and the gripper's opening,
  standardised with the training episodes' mean and spread. The reasoning's MOVE REASONING (is
  the cube below, in front of the gripper?) needs where the gripper is in 3-D; a held-out
  check showed that this, not the boxes, is where a free-running trace goes wrong
  (docs/training.md, "Where the free-running action goes wrong").
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from agent.reasoner.proprio import OBSERVATION_STATE_DIMS

from agent.reasoner.models.heads import GRIPPER_CLASS, LayoutHeads  # noqa: F401 (re-exported)

from .data import BOX_IMAGE_PX
# The state head's targets: observation.state's x, y, z (m) and gripper opening (0..1), the
# quantities a policy with proprioception takes as input.
STATE_DIMS = OBSERVATION_STATE_DIMS


def state_norm(episodes) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of the state head's targets over the episodes' steps."""
    x = np.asarray([s.state[list(STATE_DIMS)] for ep in episodes for s in ep], np.float64)
    return x.mean(0).astype(np.float32), np.maximum(x.std(0), 1e-3).astype(np.float32)


class AuxHeads(torch.nn.Module):
    def __init__(self, n_tokens: int, width: int, n_box_classes: int, state: bool,
                 points: bool = False, box: bool = True):
        super().__init__()
        self.box = torch.nn.Linear(width, n_box_classes + 1) if box and n_box_classes else None
        self.state = torch.nn.Linear(n_tokens * width, len(STATE_DIMS)) if state else None
        self.points = torch.nn.Linear(width, 2 * n_box_classes) if points and n_box_classes else None
        self.extent = torch.nn.Linear(width, 2 * n_box_classes) if self.points is not None else None
        # Per token and class: is that class's point within a cell (the point mask)? Several at
        # once, where the box head names one class a patch: two cubes in one cell are both seen.
        self.near = torch.nn.Linear(width, n_box_classes) if self.points is not None else None

    def losses(self, tokens: torch.Tensor, batch: dict) -> dict[str, torch.Tensor | float]:
        """{"box_loss", "box_acc" (on the patches that hold something), "point_loss" (the
        offsets', the extents' and the near head's), "point_px" (the mean error of an offset,
        in the labels' pixels), "extent_px" (of a half size), "near_recall" / "near_false" (the
        near head's share of the points' patches it marks, and of the others), "state_loss"
        (mean squared error in standard deviations)} for the heads there are."""
        tokens = tokens.float()
        out: dict = {}
        if self.box is not None:
            logits = self.box(tokens)
            labels = batch["patch_labels"]
            out["box_loss"] = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1))
            hit = labels > 0
            out["box_acc"] = float((logits.argmax(-1)[hit] == labels[hit]).float().mean()) \
                if hit.any() else 0.0
        if self.points is not None:
            pred = self.points(tokens).reshape(*tokens.shape[:2], -1, 2)
            mask = batch["point_mask"]
            err = (pred - batch["points"])[mask]
            cell_px = BOX_IMAGE_PX / tokens.shape[1] ** 0.5
            out["point_loss"] = F.smooth_l1_loss(err, torch.zeros_like(err), beta=0.1) \
                if mask.any() else pred.sum() * 0.0
            out["point_px"] = float(err.detach().abs().mean()) * cell_px if mask.any() else 0.0
            ext = self.extent(tokens).reshape(*tokens.shape[:2], -1, 2)
            e_err = (ext - batch["extents"])[mask]
            if mask.any():
                out["point_loss"] = out["point_loss"] + F.smooth_l1_loss(
                    e_err, torch.zeros_like(e_err), beta=0.1)
            out["extent_px"] = float(e_err.detach().abs().mean()) * cell_px if mask.any() else 0.0
            near = self.near(tokens)
            out["point_loss"] = out["point_loss"] + F.binary_cross_entropy_with_logits(
                near, mask.float())
            said = near.detach() > 0
            out["near_recall"] = float(said[mask].float().mean()) if mask.any() else 0.0
            out["near_false"] = float(said[~mask].float().mean()) if (~mask).any() else 0.0
        if self.state is not None:
            pred = self.state(tokens.reshape(tokens.shape[0], -1))
            out["state_loss"] = F.mse_loss(pred, batch["state"])
        return out


def export_heads(aux: AuxHeads, classes: list[str], grid: int, order: list[str], ckpt_dir) -> bool:
    """Writes the box, point, extent and near heads into an exported checkpoint as its layout
    heads (agent/reasoner/models/heads.py); False (nothing written) without them."""
    if aux.box is None or aux.points is None or aux.extent is None:
        return False
    heads = LayoutHeads(aux.box.in_features, classes, grid)
    heads.load_state_dict({f"{part}.{k}": v for part in LayoutHeads.PARTS
                           for k, v in getattr(aux, part).state_dict().items()})
    heads.save(ckpt_dir, order)
    return True
