"""`ecot-agent review ...`: summaries, plots, videos, comparisons and crash recovery of runs."""

from ..review.cli import add_commands  # noqa: F401  (the group lives with the review tools)
