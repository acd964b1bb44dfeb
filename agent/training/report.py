"""The loss curve of a run: total, per reasoning tag and action (train), and validation; a
vision-only run (no trace) plots its auxiliary heads' losses instead of the tags."""

from __future__ import annotations

import json
from pathlib import Path

AUX_KEYS = ("box_loss", "point_loss", "state_loss")


def read_log(path: str | Path) -> list[dict]:
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            break  # a torn last line
    return rows


def plot_loss(log_path: str | Path, png_path: str | Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = read_log(log_path)
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_loss" in r]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    if train:
        ax1.plot([r["step"] for r in train], [r["loss"] for r in train], label="train (weighted)")
    if val:
        ax1.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", label="validation")
    ax1.set(xlabel="step", ylabel="cross-entropy", yscale="log", title="loss")
    ax1.legend()
    tags = sorted({t for r in train for t in r.get("loss_by_tag", {})})
    for tag in tags:
        pts = [(r["step"], r["loss_by_tag"][tag]) for r in train if tag in r.get("loss_by_tag", {})]
        ax2.plot(*zip(*pts), label=tag, lw=2.5 if tag == "ACTION" else 1.0)
    if tags:
        ax2.set(xlabel="step", ylabel="cross-entropy per token", yscale="log",
                title="train loss per tag (ACTION = 7 action ids + EOS)")
    else:  # a vision-only run: the heads the tower trains on
        for key in AUX_KEYS:
            pts = [(r["step"], r[key]) for r in train if key in r]
            if pts:
                ax2.plot(*zip(*pts), label=f"train {key}")
            pts = [(r["step"], r[f"val_{key}"]) for r in val if f"val_{key}" in r]
            if pts:
                ax2.plot(*zip(*pts), "o--", label=f"validation {key}")
        ax2.set(xlabel="step", ylabel="loss", yscale="log",
                title="auxiliary heads (vision-only run)")
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return Path(png_path)
