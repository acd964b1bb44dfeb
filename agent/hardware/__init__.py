"""The hardware path: preflight checks, systemd integration (units, sd_notify), multi-host
Zenoh security (certificates, TLS + access control configs), and the `devices`, `preflight`,
`install-service`, `certs` and `router` commands (`agent.hardware.cli.add_commands`).

Nothing here imports torch; pyrealsense2, franka_node and cryptography are imported where used.
"""
