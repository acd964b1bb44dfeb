"""Reading recordings, complete or not. Everything is read sequentially with
`mcap.stream_reader.StreamReader`, so a file cut short by a crash reads up to its last
complete chunk; `Scan.complete` says whether the footer was reached, `Scan.indexed` whether the
indexed reader accepts the file."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader


@dataclass(frozen=True)
class Msg:
    topic: str
    schema: str
    encoding: str
    log_ns: int
    publish_ns: int
    data: bytes

    def json(self):
        return json.loads(self.data) if self.encoding == "json" else None


@dataclass
class StreamStatus:
    complete: bool = False  # the footer was read
    error: str = ""  # why reading stopped early


def records(path: str | Path, status: StreamStatus | None = None) -> Iterator[object]:
    """Every record up to the end of the last complete chunk (CRCs checked)."""
    status = status if status is not None else StreamStatus()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Footer):
                    status.complete = True
                yield rec
        except (McapError, CRCValidationError, EOFError, ValueError, OSError) as e:
            status.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__


def messages(path: str | Path, status: StreamStatus | None = None,
             metadata: list | None = None) -> Iterator[Msg]:
    """Messages in file order (metadata records are appended to `metadata` if given)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in records(path, status):
        if isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                continue
            sch = schemas.get(ch.schema_id)
            yield Msg(ch.topic, sch.name if sch else "", ch.message_encoding, rec.log_time,
                      rec.publish_time, rec.data)
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Metadata) and metadata is not None:
            metadata.append((rec.name, dict(rec.metadata)))


def is_indexed(path: str | Path) -> bool:
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, EOFError, ValueError, OSError, KeyError, AssertionError):
        return False


# Topics kept decoded in a scan, by the end of their name.
JSON_TOPICS = ("/policy/action", "/policy/trace", "/executor/command", "/safety/event",
               "/safety/estop", "/supervisor/episode", "/logger/stats", "/executor/status",
               "/twin/state")


@dataclass
class Scan:
    path: Path
    counts: Counter = field(default_factory=Counter)
    metadata: list = field(default_factory=list)  # [(name, {k: v})] in file order
    decoded: dict = field(default_factory=dict)  # suffix → [(log_ns, obj)]
    first_ns: int = 0
    last_ns: int = 0
    complete: bool = False
    indexed: bool = False
    error: str = ""

    def meta(self, name: str) -> dict:
        """The last metadata record called `name` ({} if none)."""
        found = [m for n, m in self.metadata if n == name]
        return found[-1] if found else {}

    def of(self, suffix: str) -> list:
        return self.decoded.get(suffix, [])


def scan(path: str | Path) -> Scan:
    s, status = Scan(Path(path)), StreamStatus()
    for msg in messages(path, status, s.metadata):
        s.counts[msg.topic] += 1
        s.first_ns = msg.log_ns if not s.first_ns else min(s.first_ns, msg.log_ns)
        s.last_ns = max(s.last_ns, msg.log_ns)
        if msg.encoding == "json":
            suffix = next((x for x in JSON_TOPICS if msg.topic.endswith(x)), None)
            if suffix is not None:
                try:
                    s.decoded.setdefault(suffix, []).append((msg.log_ns, msg.json()))
                except ValueError:
                    pass
    s.complete, s.error = status.complete, status.error
    s.indexed = s.complete and is_indexed(path)
    return s


def recordings(target: str | Path) -> list[Path]:
    """The MCAP files of `target`: the file itself, or every `*.mcap` under a directory."""
    p = Path(target)
    if p.is_dir():
        return sorted(p.rglob("*.mcap"))
    if not p.is_file():
        raise FileNotFoundError(f"no such file or directory: {p}")
    return [p]
