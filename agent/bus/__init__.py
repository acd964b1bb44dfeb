"""The agent's Zenoh bus: key space, typed versioned messages, sessions."""
