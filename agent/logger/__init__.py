"""The MCAP logger worker (`python -m agent.logger --config FILE`).

Pieces, each small: `topics` (key → message class), `convert` (message → Foxglove/JSON
records), `queue` (the non-blocking, frame-dropping hand-off), `sink` (an MCAP file; the live
Foxglove view), `recorder` (episodes, rotation, disk budget, metadata), `service` (the
worker's wiring), `bench` (`ecot-agent bench logger`).
"""
