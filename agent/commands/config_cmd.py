"""`ecot-agent config check FILE`: validate a run config."""

from __future__ import annotations

import json

from ..config import as_dict
from .common import config_or_exit


def add_commands(sub) -> None:
    p = sub.add_parser("config", help="validate and show run configs")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = csub.add_parser("check", help="validate FILE; exit non-zero with the reason")
    check.add_argument("file")
    check.add_argument("--show", action="store_true", help="print the resolved config as JSON")
    check.set_defaults(func=_check)


def _check(args) -> int:
    cfg = config_or_exit(args.file)
    if args.show:
        print(json.dumps(as_dict(cfg), indent=2))
    else:
        print(f"{args.file}: ok (mode {cfg.mode}, robot {cfg.robot}, policy {cfg.policy.kind})")
    return 0
