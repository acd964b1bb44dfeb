"""Fast ECoT deployment agent: supervisor, bus, executor, logger, reasoner and CLI."""

__version__ = "0.1.0"
