"""`ecot-agent`: the command line. Each command group lives in its own module, listed below,
which exposes `add_commands(subparsers)`; a group whose optional dependencies are missing still
lists its commands and says what to install when one is run."""

from __future__ import annotations

import argparse
import importlib
import sys

# The explicit registry of command modules.
COMMAND_MODULES = (
    "agent.commands.config_cmd",
    "agent.commands.run_cmd",
    "agent.commands.twin_cmd",
    "agent.commands.safety_cmd",
    "agent.commands.review_cmd",
    "agent.commands.bench_cmd",
    "agent.commands.eval_cmd",
    "agent.commands.hardware_cmd",
    "agent.commands.worker_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecot-agent", description="Fast ECoT deployment agent for a Franka Panda (real or twin).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and (name + ".").startswith(e.name + "."):  # not in this install
                continue
            raise
        module.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
