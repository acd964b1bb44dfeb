"""The real-time action executor: newest unexpired action → safety filter → franka-node."""
