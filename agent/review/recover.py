"""`ecot-agent review recover FILE [-o OUT]`: rebuild an indexed, readable MCAP from a file cut
short (the logger was killed, the disk filled): every complete chunk is kept, with its schemas,
channels and metadata, and a `recovery` metadata record says what was read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from .reader import StreamStatus, records


@dataclass(frozen=True)
class Recovered:
    source: str
    out: str
    messages: int
    complete: bool  # the source was whole already
    stopped_at: str  # why reading the source stopped ("" at its footer)


def default_out(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered{path.suffix}")


def recover(path: str | Path, out: str | Path | None = None) -> Recovered:
    path = Path(path)
    out = Path(out) if out else default_out(path)
    status = StreamStatus()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    count = 0
    with open(out, "xb") as f:
        w = Writer(f, compression=CompressionType.LZ4)
        w.start(profile="", library="ecot-agent review recover")
        for rec in records(path, status):
            if isinstance(rec, Schema):
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in channel_ids:
                    channel_ids[rec.id] = w.register_channel(
                        rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                        dict(rec.metadata))
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                w.add_message(channel_ids[rec.channel_id], log_time=rec.log_time,
                              publish_time=rec.publish_time, data=rec.data,
                              sequence=rec.sequence)
                count += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                 rec.data)
        w.add_metadata("recovery", {"source": str(path), "messages": str(count),
                                    "source_complete": str(status.complete),
                                    "stopped_at": status.error})
        w.finish()
    return Recovered(str(path), str(out), count, status.complete, status.error)
