"""Command groups of `ecot-agent`; see `agent.cli.COMMAND_MODULES`."""
