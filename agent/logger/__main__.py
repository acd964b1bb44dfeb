"""`python -m agent.logger --config FILE`: the MCAP logger worker."""

from __future__ import annotations

import argparse
import sys

from ..worker import run_worker


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent.logger",
                                     description="the MCAP logger worker of an ecot-agent run")
    parser.add_argument("--config", required=True, help="the run's YAML config")
    args = parser.parse_args(argv)
    from .service import body
    return run_worker("logger", args.config, body)


if __name__ == "__main__":
    sys.exit(main())
