"""Review tools for MCAP recordings: `reader` (complete or cut-short files), `summary`,
`plots`, `video`, `compare`, `recover`; `cli.add_commands` registers `ecot-agent review`."""
