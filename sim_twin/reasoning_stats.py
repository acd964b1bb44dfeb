"""Reasoning statistics of a demonstration dataset, as in the Fast ECoT paper's figure: per tag,
the update ratio (the fraction of the step's content that changed from the previous step of the
same episode) and the token length, mean ± std.

Update ratio of a tag between steps t-1 and t: 1 - matched / max(len(a), len(b)) over the two
token sequences, `matched` being difflib's matching-block total (0: unchanged, 1: all new).

Tokens: the twin policy's tokenizer (`tokenizer_seam`): a checkpoint directory's tokenizer, or
the reasoner's `build_tokenizer()` (the layout the twin policy trains with), or whitespace words
when neither is importable.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Callable

import numpy as np

from agent.reasoner import ecot

Tokenize = Callable[[str], list]


def whitespace_tokenize(text: str) -> list[str]:
    return text.split()


def tokenizer_seam(spec: str = "auto") -> tuple[Tokenize, str]:
    """(tokenize, description). `spec`: "auto" (the reasoner's twin tokenizer, else whitespace),
    "twin" (the reasoner's, or an error), "whitespace", or a checkpoint directory."""
    if spec == "whitespace":
        return whitespace_tokenize, "whitespace"
    try:
        if spec not in ("auto", "twin"):
            from transformers import AutoTokenizer
            tok = AutoTokenizer.from_pretrained(spec)
            name = f"tokenizer of {spec}"
        else:
            from agent.reasoner.tokenizer import build_tokenizer
            tok, name = build_tokenizer(), "agent.reasoner.tokenizer.build_tokenizer()"
    except ImportError:
        if spec != "auto":
            raise
        return whitespace_tokenize, "whitespace (the reasoner's tokenizer is not importable)"
    return (lambda text: tok.encode(" " + text, add_special_tokens=False)), name


def update_ratio(a: list, b: list) -> float:
    if not a and not b:
        return 0.0
    matched = sum(m.size for m in difflib.SequenceMatcher(None, a, b, autojunk=False)
                  .get_matching_blocks())
    return 1.0 - matched / max(len(a), len(b))


def reasoning_stats(episodes: list[list[str]], tokenize: Tokenize = whitespace_tokenize,
                    tags: tuple[str, ...] = ecot.BRIDGE_ORDER) -> dict:
    """{"tags": {TAG: {"update_ratio_mean", "update_ratio_std", "tokens_mean", "tokens_std",
    "changed_fraction"}}, "episodes", "steps"} over every episode's per-step reasoning."""
    ratios: dict[str, list[float]] = {t: [] for t in tags}
    lengths: dict[str, list[int]] = {t: [] for t in tags}
    changed: dict[str, list[bool]] = {t: [] for t in tags}
    steps = 0
    for strings in episodes:
        previous = None
        for text in strings:
            trace = ecot.parse_trace(text)
            toks = {t: tokenize(trace.get(t)) for t in tags if t in trace.tags}
            steps += 1
            for t, ids in toks.items():
                lengths[t].append(len(ids))
                if previous is not None and t in previous:
                    ratios[t].append(update_ratio(previous[t], ids))
                    changed[t].append(previous[t] != ids)
            previous = toks
    out = {}
    for t in tags:
        if not lengths[t]:
            continue
        r = np.asarray(ratios[t] or [0.0])
        n = np.asarray(lengths[t])
        out[t.rstrip(":")] = {"update_ratio_mean": round(float(r.mean()), 4),
                              "update_ratio_std": round(float(r.std()), 4),
                              "tokens_mean": round(float(n.mean()), 2),
                              "tokens_std": round(float(n.std()), 2),
                              "changed_fraction": round(float(np.mean(changed[t] or [0])), 4)}
    return {"tags": out, "episodes": len(episodes), "steps": steps}


def plot(stats: dict, out: str | Path, title: str = "") -> Path:
    """Two bar charts with ±1 std error bars: update ratio and token length per tag."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tags = list(stats["tags"])
    s = stats["tags"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, key, label, colour in ((axes[0], "update_ratio", "update ratio", "#4C72B0"),
                                   (axes[1], "tokens", "tokens", "#DD8452")):
        means = [s[t][f"{key}_mean"] for t in tags]
        stds = [s[t][f"{key}_std"] for t in tags]
        ax.bar(range(len(tags)), means, yerr=stds, capsize=4, color=colour)
        ax.set_xticks(range(len(tags)), [t.title() for t in tags], rotation=35, ha="right")
        ax.set_ylabel(f"{label} (mean ± 1 std)")
        ax.grid(axis="y", alpha=0.3)
        if key == "update_ratio":
            ax.set_ylim(0, max(1.0, max(m + d for m, d in zip(means, stds))))
    axes[0].set_title("Mean update ratio per reasoning step")
    axes[1].set_title("Mean length per reasoning step")
    fig.suptitle(title or f"{stats['episodes']} episodes, {stats['steps']} steps")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
