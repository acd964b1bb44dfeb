"""`ecot-agent devices | preflight | install-service | certs | router`: the hardware path."""

from ..hardware.cli import add_commands  # noqa: F401  (the group lives with the hardware code)
