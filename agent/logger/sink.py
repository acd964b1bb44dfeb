"""Where records go: `McapFile` (one MCAP file, chunked, flushed on a clock so that a
`kill -9` loses at most the open chunk) and `LiveView` (a Foxglove WebSocket server)."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .convert import Record, SchemaDef

log = logging.getLogger("ecot.logger")

COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
               "zstd": CompressionType.ZSTD}


class McapFile:
    """One open MCAP file. Schemas and channels are registered on first use."""

    def __init__(self, path: str | Path, compression: str = "lz4", chunk_bytes: int = 4 << 20):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "xb")  # never overwrite a recording
        self._writer = Writer(self._stream, chunk_size=chunk_bytes,
                              compression=COMPRESSION[compression])
        self._writer.start(profile="", library="ecot-agent logger (mcap-python)")
        self._schemas: dict[SchemaDef, int] = {}
        self._channels: dict[str, int] = {}
        self.opened_mono = time.monotonic()
        self.messages = 0
        self.closed = False

    def _channel(self, topic: str, schema: SchemaDef) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._writer.register_schema(schema.name, schema.encoding, schema.data)
                self._schemas[schema] = sid
            cid = self._writer.register_channel(topic, schema.message_encoding, sid)
            self._channels[topic] = cid
        return cid

    def write(self, rec: Record) -> None:
        self._writer.add_message(self._channel(rec.topic, rec.schema), log_time=rec.log_ns,
                                 publish_time=rec.publish_ns, data=rec.data)
        self.messages += 1

    def metadata(self, name: str, values: dict) -> None:
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS (survives a kill of this process)."""
        self._writer.flush()

    @property
    def size_bytes(self) -> int:
        return self._stream.tell()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()


class LiveView:
    """Foxglove WebSocket server (foxglove-sdk) fed with the same records as the files."""

    def __init__(self, host: str, port: int, name: str):
        import foxglove
        self._fg = foxglove
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name=name, host=host, port=port,
                                             context=self._context)
        self._channels: dict[str, object] = {}
        log.info("live view: Foxglove WebSocket on ws://%s:%d", host, self._server.port)

    @property
    def port(self) -> int:
        return self._server.port

    def write(self, rec: Record) -> None:
        ch = self._channels.get(rec.topic)
        if ch is None:
            schema = self._fg.Schema(name=rec.schema.name, encoding=rec.schema.encoding,
                                     data=rec.schema.data)
            ch = self._fg.Channel(rec.topic, schema=schema,
                                  message_encoding=rec.schema.message_encoding,
                                  context=self._context)
            self._channels[rec.topic] = ch
        if ch.has_sinks():
            ch.log(rec.data, log_time=rec.log_ns)

    def close(self) -> None:
        self._server.stop()
