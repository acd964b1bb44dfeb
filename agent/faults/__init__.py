"""Fault injection against the twin through the full agent (`ecot-agent bench faults`).

Every fault comes from outside the agent's processes: signals to a worker, publishers on the
agent's own keys (floods, replays, malformed payloads), a lossy and delayed relay standing in
for the policy, restarts of the twin, bad configs. See docs/faults.md.
"""
