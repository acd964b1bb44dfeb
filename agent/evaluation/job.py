"""One evaluation job in its own process: `run_agent` on a config, per-step latencies from the
Trace messages, the results as JSON.  `python -m agent.evaluation.job --config F --out F.json`"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time


def _follows(run_dir) -> dict | None:
    """Action follows MOVE over the run's MCAPs (None with the logger off); a recording that
    cannot be read costs the figure, never the job's results."""
    from agent.review.follows import follows_in
    try:
        return follows_in(run_dir)
    except Exception as e:  # noqa: BLE001 - the episodes' results are what matters here
        logging.getLogger("eval-job").warning("action follows MOVE: %s unreadable (%s)",
                                              run_dir, e)
        return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--config", required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s eval-job %(levelname)s: %(message)s")
    from agent.config import load_config
    from agent.supervisor import RunError, install_signal_stop, run_agent
    cfg = load_config(args.config)
    stopping = threading.Event()
    install_signal_stop(stopping)
    steps: list[dict] = []
    lock = threading.Lock()

    def on_trace(t) -> None:
        ms = (t.t_ready_mono_ns - t.t_start_mono_ns) / 1e6 if t.t_start_mono_ns else None
        with lock:
            steps.append({"episode_id": t.episode_id, "seq": t.seq, "mode": t.mode, "ms": ms,
                          "tokens": sum(int(s.get("tokens_generated", 0)) for s in t.steps)})

    t0 = time.monotonic()
    out = {"config": args.config, "mode": cfg.policy.mode, "task": cfg.twin.task}
    try:
        results, run_dir = run_agent(cfg, stopping=stopping, on_trace=on_trace)
        out.update(episodes=[r.to_json() for r in results], run_dir=str(run_dir), error=None)
        out["follows_move"] = _follows(run_dir)
    except RunError as e:
        out.update(episodes=[], run_dir=None, error=str(e))
    with lock:
        out["steps"] = list(steps)
    out["wall_s"] = round(time.monotonic() - t0, 1)
    with open(args.out, "w") as f:
        json.dump(out, f)
    return 0 if out["error"] is None else 1


if __name__ == "__main__":
    raise SystemExit(main())
