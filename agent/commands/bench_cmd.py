"""`ecot-agent bench ...`: benchmarks that print figures (ratios measured side by side)."""

from __future__ import annotations

import importlib

# The explicit registry of benchmarks: name -> (module with add_arguments/run, help).
BENCHES = {
    "logger": ("agent.logger.bench", "MCAP logger: 30 fps 640x480 JPEG + traces + 50 Hz commands"),
    "reasoner": ("agent.reasoner.bench", "reasoning modes side by side: latency, tokens, speedup"),
    "executor": ("agent.executor.bench", "executor loop jitter and the agent's own overhead"),
    "faults": ("agent.faults.bench", "fault injection against the twin through the full agent"),
}


def add_commands(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: " + ", ".join(BENCHES))
    bsub = p.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, (module_name, help_text) in BENCHES.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name and (module_name + ".").startswith(e.name + "."):
                continue  # not part of this checkout yet
            raise
        b = bsub.add_parser(name, help=help_text)
        module.add_arguments(b)
        b.set_defaults(func=module.run)
