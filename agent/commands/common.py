"""Helpers shared by command modules: loading a config with a one-line error."""

from __future__ import annotations

import sys

from ..config import AgentConfig, ConfigError, load_config


class CommandError(SystemExit):
    """Exit with one clear line on stderr and a non-zero code."""

    def __init__(self, message: str, code: int = 2):
        print(f"ecot-agent: error: {message}", file=sys.stderr)
        super().__init__(code)


def config_or_exit(path: str) -> AgentConfig:
    try:
        return load_config(path)
    except ConfigError as e:
        raise CommandError(f"bad config: {e}") from None
