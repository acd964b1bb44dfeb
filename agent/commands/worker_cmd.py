"""`ecot-agent worker NAME --config FILE`: run one worker in the foreground (debugging)."""

from __future__ import annotations

import importlib

from .common import CommandError, config_or_exit


def add_commands(sub) -> None:
    p = sub.add_parser("worker", help="run one worker process in the foreground")
    p.add_argument("name", choices=("twin", "camera", "policy", "executor", "logger"))
    p.add_argument("--config", required=True)
    p.set_defaults(func=_worker)


def _worker(args) -> int:
    from ..workers import workers_for
    cfg = config_or_exit(args.config)
    spec = next((s for s in workers_for(cfg) if s.name == args.name), None)
    if spec is None:
        raise CommandError(f"worker {args.name} is not part of a {cfg.mode} run")
    module = importlib.import_module(spec.module)
    return module.main(["--config", args.config])
