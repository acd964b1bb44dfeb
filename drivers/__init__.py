"""Hardware adapters. `drivers.realsense`: the D455 camera (color + aligned depth).

Nothing here defines Zenoh topics of its own; `drivers.camera_worker` publishes on the agent's
keys through `agent.bus` (the one exception the worker registry names). No torch anywhere.
"""
