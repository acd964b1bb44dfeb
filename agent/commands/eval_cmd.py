"""`ecot-agent eval`: closed-loop evaluation of reasoning modes in the twin, with a report."""

from __future__ import annotations


def add_commands(sub) -> None:
    from ..evaluation.cli import add_arguments, run
    p = sub.add_parser("eval", help="closed-loop episodes in the twin per mode and suite: the "
                                    "paper's tables, action faithfulness, a report")
    add_arguments(p)
    p.set_defaults(func=run)
