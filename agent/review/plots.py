"""`review --plot OUT.png`: latency over time, a histogram per stage, and a timeline of which
reasoning steps changed from one control step to the next."""

from __future__ import annotations

from .reader import Scan
from .summary import STAGES, _episodes, latency_samples

COLORS = {"capture_to_start": "#4c72b0", "reasoning": "#dd8452", "ready_to_sent": "#55a868",
          "capture_to_sent": "#c44e52"}


def _series(scans: list[Scan]):
    lat = {k: [] for k in STAGES}
    traces = []
    for _, parts in sorted(_episodes(scans).items()):
        actions = [o for s in parts for _, o in s.of("/policy/action")]
        commands = [o for s in parts for _, o in s.of("/executor/command")]
        for stage, xs in latency_samples(actions, commands).items():
            lat[stage] += xs
        traces += [o for s in parts for _, o in s.of("/policy/trace")]
    t0 = min((t for xs in lat.values() for t, _ in xs), default=0)
    return {k: [((t - t0) * 1e-9, ms) for t, ms in xs] for k, xs in lat.items()}, traces


def changes(traces: list[dict]) -> tuple[list[str], list[list[int]]]:
    """Tags in first-seen order and, per trace, 1 where a tag's text differs from the previous
    trace (the first trace: all 1), 0 where it was kept, -1 where the tag is absent."""
    tags: list[str] = []
    for t in traces:
        for s in t.get("steps") or []:
            if s.get("tag") not in tags:
                tags.append(s.get("tag"))
    prev: dict[str, str] = {}
    grid = []
    for t in traces:
        now = {s.get("tag"): s.get("text", "") for s in t.get("steps") or []}
        grid.append([-1 if tag not in now else int(prev.get(tag) != now[tag]) for tag in tags])
        prev = now
    return tags, grid


def plot(scans: list[Scan], out: str, title: str = "") -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import ListedColormap

    lat, traces = _series(scans)
    fig = plt.figure(figsize=(14, 11), dpi=110)
    gs = fig.add_gridspec(3, 4, height_ratios=[1.1, 0.9, 1.1], hspace=0.45, wspace=0.3)
    ax = fig.add_subplot(gs[0, :])
    for stage, xs in lat.items():
        if xs:
            ax.plot([t for t, _ in xs], [ms for _, ms in xs], ".-", ms=3, lw=0.8,
                    label=stage, color=COLORS[stage])
    ax.set(xlabel="time since first capture (s)", ylabel="latency (ms)",
           title="latency per control step")
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=min(0, ax.get_ylim()[0]), top=ax.get_ylim()[1] * 1.25)
    ax.legend(loc="upper left", ncol=4, fontsize=9, framealpha=0.9)
    for i, stage in enumerate(STAGES):
        h = fig.add_subplot(gs[1, i])
        vals = [ms for _, ms in lat[stage]]
        if vals:
            h.hist(vals, bins=30, color=COLORS[stage])
            p50, p99 = np.percentile(vals, [50, 99])
            h.axvline(p50, color="k", lw=1)
            h.set_title(f"{stage}\np50 {p50:.1f} ms, p99 {p99:.1f} ms", fontsize=10)
        else:
            h.set_title(f"{stage}\nno samples", fontsize=10)
        h.set_xlabel("ms")
        h.grid(alpha=0.3)
    tl = fig.add_subplot(gs[2, :])
    tags, grid = changes(traces)
    if grid:
        img = np.array(grid).T
        cmap = ListedColormap(["#f0f0f0", "#c8d6e5", "#e15759"])  # absent, kept, changed
        tl.imshow(img + 1, aspect="auto", interpolation="nearest", cmap=cmap, vmin=0, vmax=2)
        tl.set_yticks(range(len(tags)), [t.rstrip(":") for t in tags], fontsize=9)
        tl.set_xlabel("control step (trace index)")
        tl.set_title("reasoning steps regenerated with new text (red) or kept (blue)")
    else:
        tl.set_title("no reasoning traces")
        tl.axis("off")
    if title:
        fig.suptitle(title, fontsize=12)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out
