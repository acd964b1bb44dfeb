"""Reading a run's logs back: the MCAP files (also an unfinished one, chunk by chunk, as after
`kill -9` of the logger) and the workers' log files."""

from __future__ import annotations

import json
from pathlib import Path


def read_topic(run_dir: Path | None, suffix: str) -> list[dict]:
    """Every JSON message on the topic ending in `suffix` (e.g. `safety/event`), oldest first,
    from all MCAP files in `run_dir`; a file cut short yields its completed chunks."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    if run_dir is None:
        return []
    out: list[tuple[int, dict]] = []
    for path in sorted(run_dir.glob("*.mcap")):
        channels: dict[int, str] = {}
        with open(path, "rb") as f:
            try:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message) and channels.get(rec.channel_id, "").endswith(
                            suffix):
                        try:
                            out.append((rec.log_time, json.loads(rec.data)))
                        except ValueError:
                            continue
            except (McapError, EOFError, ValueError, OSError):
                pass  # the end of a file the logger did not close
    return [d for _, d in sorted(out, key=lambda x: x[0])]


def worker_log(run_dir: Path | None, worker: str) -> str:
    if run_dir is None:
        return ""
    try:
        return (run_dir / "logs" / f"{worker}.log").read_text(errors="replace")
    except OSError:
        return ""
