"""`ecot-agent run`: the supervisor. Starts the workers, runs N episodes, stops in order."""

from __future__ import annotations

import json
import logging
import sys
import threading

from ..config import ConfigError, replace
from .common import CommandError, config_or_exit


def add_commands(sub) -> None:
    p = sub.add_parser("run", help="run episodes: the twin or the real cell, policy, executor, logger")
    p.add_argument("--config", required=True, help="run config (e.g. configs/sim.yaml)")
    p.add_argument("--policy", choices=("expert", "reasoner"), help="override policy.kind")
    p.add_argument("--mode", help="override policy.mode (reasoner)")
    p.add_argument("--episodes", type=int, help="override episodes.count")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results")
    p.add_argument("--quiet", action="store_true", help="no live reasoning trace")
    p.add_argument("--preflight", action="store_true",
                   help="run the preflight checklist once the workers are up (always under systemd)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=_run)


def _overrides(cfg, args):
    try:
        if args.policy:
            cfg = replace(cfg, policy=replace(cfg.policy, kind=args.policy))
        if args.mode:
            cfg = replace(cfg, policy=replace(cfg.policy, mode=args.mode))
        if args.episodes is not None:
            cfg = replace(cfg, episodes=replace(cfg.episodes, count=args.episodes))
    except (ConfigError, ValueError) as e:
        raise CommandError(f"bad override: {e}") from None
    return cfg


def _run(args) -> int:
    from ..supervisor import RunError, install_signal_stop, run_agent

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s supervisor %(levelname)s: %(message)s")
    cfg = _overrides(config_or_exit(args.config), args)
    stopping = threading.Event()
    install_signal_stop(stopping)
    progress = _Progress(cfg.episodes.count, cfg.episodes.max_duration_s)
    try:
        results, run_dir = run_agent(cfg, stopping=stopping, on_episode=progress.episode,
                                     on_tick=progress.tick,
                                     on_trace=None if args.quiet else progress.trace,
                                     preflight=True if args.preflight else None)
    except RunError as e:
        progress.close()
        raise CommandError(str(e), code=1) from None
    progress.close()
    judged = [r for r in results if r.success is not None]
    rate = sum(bool(r.success) for r in judged) / len(judged) if judged else None
    if args.json:
        print(json.dumps({"episodes": [r.to_json() for r in results], "success_rate": rate,
                          "run_dir": str(run_dir)}))
    else:
        shown = "n/a" if rate is None else f"{rate:.0%}"
        print(f"{len(results)} episodes, success rate {shown}; logs in {run_dir}")
    return 0 if len(results) == cfg.episodes.count else 1


class _Progress:
    """One line per episode, and a progress bar over the running one (stderr)."""

    def __init__(self, episodes: int, limit_s: float):
        from tqdm import tqdm
        self._tqdm, self.episodes, self.limit_s = tqdm, episodes, limit_s
        self.bar = None
        self.index = 0
        self._shown = 0.0
        self.enabled = sys.stderr.isatty()  # a log file gets the per-episode lines only

    def tick(self, elapsed_s: float, steps: int) -> None:
        import time
        if not self.enabled or time.monotonic() - self._shown < 0.25:
            return
        self._shown = time.monotonic()
        if self.bar is None:
            self.bar = self._tqdm(total=round(self.limit_s), unit="s", file=sys.stderr,
                                  desc=f"episode {self.index + 1}/{self.episodes}", leave=False,
                                  bar_format="{desc} {bar} {n:.0f}/{total:.0f} s {postfix}")
        self.bar.n = min(elapsed_s, self.limit_s)
        self.bar.set_postfix_str(f"{steps} actions", refresh=False)
        self.bar.refresh()

    def trace(self, t) -> None:
        """One compact line per reasoning step: subtask, move and timing (from the trace the
        action was conditioned on, so a fast-async step shows its cached reasoning too)."""
        from agent.reasoner import ecot
        trace = ecot.parse_trace(t.text)
        parts = [f"{tag.rstrip(':').lower()}: {trace.get(tag).strip()[:48]}"
                 for tag in (ecot.SUBTASK, ecot.MOVE) if trace.get(tag).strip()]
        if not parts:
            parts = [t.text.strip().replace("\n", " ")[:96]]
        ms = (t.t_ready_mono_ns - t.t_start_mono_ns) / 1e6 if t.t_start_mono_ns else 0.0
        self._tqdm.write(f"  step {t.seq:4d} [{t.mode}] {' | '.join(parts)} ({ms:.0f} ms)",
                         file=sys.stderr)

    def episode(self, r) -> None:
        self.close()
        outcome = {True: "success", False: "failure", None: "ended"}[r.success]
        print(f"episode {r.index + 1}/{self.episodes}: {outcome} ({r.end_reason}) in "
              f"{r.duration_s:.1f} s, {r.steps} actions ({r.applied} applied, {r.late} late, "
              f"{r.rearmed} re-arms), task {r.task}: {r.mcap}", file=sys.stderr)
        self.index += 1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
