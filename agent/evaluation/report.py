"""Aggregation (success per suite, latency per mode), the --json summary, and the report:
Markdown tables (the paper's Table 1, Table 4, action faithfulness) with PNG plots."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from .plan import MAIN_SUITES, OOD_SUITE


def _rate(eps: list[dict]) -> float | None:
    return sum(bool(e.get("success")) for e in eps) / len(eps) if eps else None


def summarize(results: list[dict], group: str) -> dict:
    """{MODE: {"suites": {SUITE: {"success_rate", "episodes"}}, "success_rate" (mean over the
    main suites run), "ood_success_rate", "latency_ms": {"mean", "std", "n"}, "actions":
    {"published", "applied_rate", "late_rate"} (None for results without the counts),
    "errors"}}."""
    out: dict[str, dict] = {}
    for r in (r for r in results if r["group"] == group):
        m = out.setdefault(r["mode"], {"suites": {}, "_eps": {}, "_ms": [], "_act": [],
                                       "_fm": [], "errors": [], "label": r.get("label", ""),
                                       "reused": False})
        m["reused"] |= bool(r.get("reused"))  # Table 1's runs, counted again in the ablation
        m["_eps"].setdefault(r["suite"], []).extend(r["episodes"])
        m["_ms"] += [s["ms"] for s in r["steps"] if s.get("ms") is not None]
        m["_act"].extend(
            (int(e.get("steps", 0)), int(e["actions_applied"]), int(e.get("actions_late", 0)))
            for e in r["episodes"] if "actions_applied" in e)
        if r.get("follows_move"):
            m["_fm"].append(r["follows_move"])
        if r.get("error"):
            m["errors"].append(f"{r['task']}: {r['error']}")
    for m in out.values():
        eps, ms, act, fm = m.pop("_eps"), m.pop("_ms"), m.pop("_act"), m.pop("_fm")
        n = sum(f["steps"] for f in fm)
        m["follows_move"] = ({"steps": n, "rate": round(sum(f["followed"] for f in fm) / n, 4)}
                             if n else None)
        published = sum(a[0] for a in act)
        m["actions"] = ({"published": published,
                         "applied_rate": round(sum(a[1] for a in act) / published, 4),
                         "late_rate": round(sum(a[2] for a in act) / published, 4)}
                        if published else None)
        m["suites"] = {s: {"success_rate": _rate(e), "episodes": len(e)} for s, e in eps.items()}
        main = [v["success_rate"] for s, v in m["suites"].items()
                if s != OOD_SUITE and v["success_rate"] is not None]
        m["success_rate"] = float(np.mean(main)) if main else None
        if OOD_SUITE in m["suites"]:
            m["ood_success_rate"] = m["suites"][OOD_SUITE]["success_rate"]
        m["latency_ms"] = ({"mean": round(float(np.mean(ms)), 1), "std": round(float(np.std(ms)), 1),
                            "n": len(ms)} if ms else {"mean": None, "std": None, "n": 0})
    return out


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.0f}"


def _lat(m) -> str:
    lat = m["latency_ms"]
    return "–" if lat["mean"] is None else f"{lat['mean']:.0f} ± {lat['std']:.0f}"


def _applied(m) -> str:
    a = m.get("actions")
    return "–" if not a else f"{_pct(a['applied_rate'])} / {_pct(a['late_rate'])}"


def table1_md(modes: dict, ood: bool) -> str:
    suites = [s for s in MAIN_SUITES if any(s in m["suites"] for m in modes.values())]
    head = ["Method"] + [f"{s} SR (%)" for s in suites] + ["Average SR (%)"]
    head += (["OOD SR (%)"] if ood else []) + ["Latency per step (ms)",
                                               "Actions applied / late (%)",
                                               "Action follows MOVE (%)"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for mode, m in modes.items():
        cells = [mode] + [_pct(m["suites"].get(s, {}).get("success_rate")) for s in suites]
        cells += [_pct(m["success_rate"])] + ([_pct(m.get("ood_success_rate"))] if ood else [])
        fm = m.get("follows_move")
        rows.append("| " + " | ".join(cells + [_lat(m), _applied(m),
                                               _pct(fm["rate"] if fm else None)]) + " |")
    n = {s: max((m["suites"].get(s, {}).get("episodes", 0) for m in modes.values()), default=0)
         for s in suites}
    return "\n".join(rows) + "\n\nEpisodes per suite and mode: " + \
        ", ".join(f"{s} {n[s]}" for s in suites) + ". Action follows MOVE: the share of the " \
        "steps whose MOVE names a motion on which the action made it (agent/review/follows.py; " \
        "from the MCAPs, – without them).\n"


def table4_md(ablation: dict, skipped: dict[str, str]) -> str:
    rows = ["| High-level step | Low-level step | mode | Success (%) | Latency per step (ms) |",
            "|---|---|---|---|---|"]
    from .ablation import ABLATION_ROWS
    for label, mode in ABLATION_ROWS.items():
        hi, _, lo = label.partition("/")
        hi, lo = (hi, lo) if lo else (label, label)
        m = ablation.get(mode)
        cells = [_pct(m["success_rate"]), _lat(m)] if m else [f"not run: {skipped.get(mode, '')}", "–"]
        rows.append(f"| {hi.replace('inf', '∞')} | {lo.replace('inf', '∞')} | `{mode}`"
                    + (" (Table 1's runs)" if m and m.get("reused") else "") + " | "
                    + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def af_md(af: dict) -> str:
    if not af:
        return ""
    tags = next(iter(af.values()))["tags"]
    rows = ["| mode | n | " + " | ".join(f"AF{i} (after {t.rstrip(':').lower()})" for i, t in
                                          enumerate(tags)) + " |", "|" + "---|" * (len(tags) + 2)]
    for mode, v in af.items():
        rows.append(f"| {mode} | {v['n']} | " + " | ".join(
            "–" if mu is None else f"{mu:.3f} ± {sd:.3f}" for mu, sd in zip(v["mean"], v["std"]))
            + " |")
    return "\n".join(rows) + "\n"


def plot_latency(modes: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [k for k, m in modes.items() if m["latency_ms"]["mean"] is not None]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.bar(names, [modes[k]["latency_ms"]["mean"] for k in names],
            yerr=[modes[k]["latency_ms"]["std"] for k in names], capsize=4)
    ax1.set(ylabel="ms per step", title="latency per step (mean ± std)")
    ax1.tick_params(axis="x", rotation=30)
    ax2.bar(names, [100 * (modes[k]["success_rate"] or 0) for k in names], color="tab:green")
    ax2.set(ylabel="%", title="success rate (mean over suites)", ylim=(0, 100))
    ax2.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_af(af: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 4))
    for mode, v in af.items():
        mu = np.array([np.nan if x is None else x for x in v["mean"]], float)
        sd = np.array([np.nan if x is None else x for x in v["std"]], float)
        x = np.arange(len(mu))
        ax.plot(x, mu, "o-", label=mode)
        ax.fill_between(x, mu - sd, mu + sd, alpha=0.15)
    tags = next(iter(af.values()))["tags"]
    ax.set_xticks(range(len(tags)), [f"{i}\n{t.rstrip(':').lower()}" for i, t in enumerate(tags)],
                  fontsize=7)
    ax.set(ylabel="AF_i = L1(A_i, A)", title="action faithfulness (action forced after i steps)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(out_dir: Path, summary: dict, settings: dict) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    parts = [f"# Twin evaluation ({time.strftime('%Y-%m-%d %H:%M')})\n",
             "Closed-loop episodes in the MuJoCo twin through the full agent (supervisor, twin, "
             "reasoning worker, executor with the safety filter, logger; real processes and Zenoh).\n",
             "## Settings\n", "```", json.dumps(settings, indent=2), "```\n"]
    if summary.get("modes"):
        plot_latency(summary["modes"], out_dir / "table1.png")
        parts += ["## Table 1 (the paper's LIBERO table, for the twin)\n",
                  table1_md(summary["modes"], bool(settings.get("ood"))),
                  "Latency: the reasoning worker's time per control step (frame in → action out), "
                  "every step of every episode. On a CPU host it scales with the host's speed "
                  "(the settings' `python_loop_ms`: a fixed Python loop, lower is faster).\n",
                  "Actions applied / late: of the policy's actions, the share the executor moved "
                  "on, and the share already older than their TTL when published (the step took "
                  "longer than an action may live: no executor may apply it). The rest came while "
                  "the arm was disarmed after a silence stop, or were captured before its re-arm. "
                  "A mode well under 100 % applied was held back by its speed on this host as "
                  "much as by the policy.\n",
                  "![table 1](table1.png)\n"]
    if "ablation" in summary:
        parts += ["## Table 4: update frequency of high/low-level reasoning "
                  f"({settings.get('ablation_suite')})\n",
                  table4_md(summary["ablation"], summary.get("ablation_skipped", {}))]
    if summary.get("faithfulness"):
        plot_af(summary["faithfulness"], out_dir / "faithfulness.png")
        parts += ["## Action faithfulness\n",
                  "AF_i = L1 distance (normalised 7-D action) between the action forced after the "
                  "first i reasoning steps and the mode's action, on consecutive recorded frames "
                  "(see agent/evaluation/faithfulness.py).\n", af_md(summary["faithfulness"]),
                  "![faithfulness](faithfulness.png)\n"]
    errors = [e for m in summary.get("modes", {}).values() for e in m.get("errors", [])]
    if errors:
        parts += ["## Errors\n"] + [f"- {e}" for e in errors]
    path = out_dir / "REPORT.md"
    path.write_text("\n".join(parts) + "\n")
    return path


def machine() -> dict:
    return {"cpus": os.cpu_count(), "load_average_1m": round(os.getloadavg()[0], 2)}


def python_loop_ms(iterations: int = 1_000_000, repeats: int = 3) -> float:
    """The host's speed, for comparing reports across machines and days: the best of `repeats`
    timings of a fixed pure-Python loop, in ms. The agent's per-step latencies on a CPU host
    scale with it (docs/training.md, session 33: a host 2.5x slower than another's, the same
    code and checkpoint, gave 2.3-2.7x the latencies)."""
    best = float("inf")
    for _ in range(repeats):
        t0, total = time.perf_counter(), 0
        for i in range(iterations):
            total += i
        best = min(best, time.perf_counter() - t0)
    return round(1000 * best, 1)
