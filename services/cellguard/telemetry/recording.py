"""MCAP recordings of the bus: protobuf schemas embedded, topic = key expression.

Any MCAP reader decodes them from the embedded schemas alone (schema encoding
``protobuf``, data a FileDescriptorSet; message encoding ``protobuf``).
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2
from mcap.writer import CompressionType, Writer

from cellguard.runtime.streams import full_name, split_key, message_type
from cellguard.v1 import messages_pb2 as pb

PROFILE = ""
LIBRARY = "cellguard"


def file_descriptor_set() -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    fd = descriptor_pb2.FileDescriptorProto()
    pb.DESCRIPTOR.CopyToProto(fd)
    fds.file.append(fd)
    return fds.SerializeToString()


class McapBusWriter:
    """Writes raw bus payloads to MCAP, registering schemas and channels on first sight."""

    def __init__(self, stream, *, chunk_size: int = 1 << 20):
        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._fds = file_descriptor_set()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}

    def channel_for(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            _, _, stream = split_key(topic)
            name = full_name(message_type(stream))
            schema = self._schemas.get(name)
            if schema is None:
                schema = self._writer.register_schema(name=name, encoding="protobuf", data=self._fds)
                self._schemas[name] = schema
            ch = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema)
            self._channels[topic] = ch
            self._seq[ch] = 0
            self.counts[topic] = 0
        return ch

    def write(self, topic: str, payload: bytes, *, log_time_ns: int, publish_time_ns: int) -> None:
        ch = self.channel_for(topic)
        self._seq[ch] = (self._seq[ch] + 1) & 0xFFFFFFFF   # MCAP's sequence is uint32: it wraps
        self._writer.add_message(channel_id=ch, log_time=log_time_ns, data=payload,
                                 publish_time=publish_time_ns, sequence=self._seq[ch])
        self.counts[topic] += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name=name, data=data)

    def flush(self) -> None:
        """Finish the chunk in progress and write everything so far to the file (readable by
        ``mcap recover`` if the process dies later). Every flush ends a chunk: not per message."""
        self._writer.flush()

    def finish(self) -> None:
        self._writer.finish()
