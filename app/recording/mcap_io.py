"""Session MCAP files: the raw streams of a live session, written as they arrive, read back
in order (a file a crash cut short included), for replay and for standard viewers.

Layout (one file per recorder start):
- one channel per topic (``camera/cloud``, ``robot/state``, ... as in ``topics``; the Zenoh
  key minus ``handover/<namespace>/``), message encoding ``msgpack``, carrying the exact
  payload that travelled, so a replay republishes the same bytes. ``log_time`` is the
  receive time (ns since the epoch), ``publish_time`` the header's capture time and
  ``sequence`` the header's ``seq``; the schema record only names the message type
  (``handover.CameraCloud``; msgpack is self-describing). A payload whose header is
  unreadable is recorded too, with ``publish_time = log_time``, and counted ``unstamped``.
- optionally the viewer channels of :mod:`app.recording.mcap_viewer` (JSON, Foxglove schemas).
- a ``handover`` metadata record: namespace, software and message schema versions.

Crash safety: the mcap writer keeps the chunk in progress in memory, so chunks end, and
reach the file (flushed to the OS, not fsynced), when ``chunk_bytes`` of payload have
gathered or ``flush_interval_s`` has passed since the last flush, whichever comes first. A
killed writer loses only that last chunk. A file without its summary and footer (the writer
never closed it) is read up to its last complete chunk, by reading records in file order
rather than through the summary index; a reader may follow a file while it is written.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import struct
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Iterable, Iterator, Literal

import msgspec
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from app.recording import mcap_viewer
from app.runtime.messages import SCHEMA_VERSION, ArrayError, Decoder, Header, topics
from app.version import software_version
from core.errors import InputError

_log = logging.getLogger(__name__)

RAW_ENCODING = "msgpack"
VIEWER_ENCODING = "json"
METADATA_NAME = "handover"
#: what a session recorder subscribes to: every topic with a message type
RECORDED_TOPICS: tuple[str, ...] = tuple(topics.TYPES)

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
# chunks end on our flushes only (the writer's own size limit would leave a chunk in the
# file's buffer, out of a crash's reach)
_NO_SIZE_LIMIT = 1 << 62
_SEQUENCE_MASK = 0xFFFFFFFF  # MCAP sequences are uint32


@dataclasses.dataclass(frozen=True)
class McapConfig:
    """``chunk_bytes`` and ``flush_interval_s`` bound what a killed recorder loses;
    ``viewer`` adds the Foxglove channels."""

    chunk_bytes: int = 1 << 20
    flush_interval_s: float = 1.0
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    viewer: bool = True

    def __post_init__(self):
        if not (isinstance(self.chunk_bytes, int) and self.chunk_bytes > 0):
            raise ValueError(f"mcap chunk_bytes must be a positive integer, got {self.chunk_bytes!r}")
        if not self.flush_interval_s > 0:
            raise ValueError(f"mcap flush_interval_s must be > 0, got {self.flush_interval_s!r}")
        if self.compression not in _COMPRESSION:
            raise ValueError(f"mcap compression {self.compression!r} must be one of {sorted(_COMPRESSION)}")


def next_free_path(path: Path) -> Path:
    """``path`` if nothing is there, else ``stem.1.mcap``, ``stem.2.mcap``, ...: a restarted
    recorder starts a new file and never overwrites the one a crash left."""
    path = Path(path)
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate


class _Stamped(msgspec.Struct):
    """Just the header of any message (other fields are skipped)."""

    header: Header


_STAMP = msgspec.msgpack.Decoder(_Stamped)


def header_of(payload: bytes) -> Header | None:
    try:
        return _STAMP.decode(payload).header
    except (msgspec.DecodeError, ArrayError):
        return None


def _ns(t_s: float) -> int | None:
    """MCAP times are unsigned nanoseconds; ``None`` for a time they cannot hold."""
    return round(t_s * 1e9) if 0 <= t_s < 2**63 / 1e9 else None


class SessionMcapWriter:
    """Writes a session's messages to a new MCAP file at ``path`` (refuses an existing one).

    Use from one thread: :meth:`write` each message as it arrives, :meth:`flush_if_due`
    when idle, :meth:`close` at the end (writes the summary and footer).
    """

    def __init__(self, path: str | Path, config: McapConfig = McapConfig(), *, namespace: str,
                 clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self.config = config
        self.written: Counter[str] = Counter()  # messages per raw topic
        self.unstamped = 0
        self.viewer_errors = 0
        self.flushes = 0
        self._clock = clock
        self._file = open(self.path, "xb")
        self._writer = Writer(self._file, chunk_size=_NO_SIZE_LIMIT, compression=_COMPRESSION[config.compression])
        self._writer.start(library=f"handover {software_version()}; {LIBRARY_IDENTIFIER}")
        self._writer.add_metadata(METADATA_NAME, {"namespace": namespace, "software_version": software_version(),
                                                  "message_schema_version": str(SCHEMA_VERSION)})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._decoders = {topic: Decoder(t) for topic, t in topics.TYPES.items() if t in mcap_viewer.VIEWED_TYPES}
        self._namespace = namespace
        self._pending_bytes = 0
        self._last_flush = clock()
        self._closed = False
        self.flush()

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, encoding, data)
        return self._schemas[name]

    def _channel(self, topic: str, encoding: str) -> int:
        if topic not in self._channels:
            if encoding == RAW_ENCODING:
                type_name = topics.TYPES[topic].__name__ if topic in topics.TYPES else "unknown"
                schema = self._schema(f"handover.{type_name}", "", b"")
                metadata = {"zenoh_key": topics.key(self._namespace, topic)}
            else:
                name = mcap_viewer.TOPIC_SCHEMAS[topic]
                schema, metadata = self._schema(name, "jsonschema", mcap_viewer.SCHEMAS[name]), {}
            self._channels[topic] = self._writer.register_channel(topic, encoding, schema, metadata)
        return self._channels[topic]

    def write(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """Record ``payload`` as received on ``topic`` (e.g. ``camera/cloud``) at ``log_time_ns``."""
        header = header_of(payload)
        publish_ns = _ns(header.capture_time_s) if header is not None else None
        if publish_ns is None:
            self.unstamped += 1
        sequence = header.seq & _SEQUENCE_MASK if header is not None else 0
        self._writer.add_message(self._channel(topic, RAW_ENCODING), log_time_ns, payload,
                                 publish_ns if publish_ns is not None else log_time_ns, sequence)
        self.written[topic] += 1
        self._pending_bytes += len(payload)
        if self.config.viewer and topic in self._decoders:
            self._write_viewer(self._decoders[topic].decode(payload), log_time_ns)
        self.flush_if_due()

    def _write_viewer(self, msg, log_time_ns: int) -> None:
        if msg is None:  # the decoder counted and logged why
            return
        try:
            views = mcap_viewer.viewer_messages(msg)
        except ValueError as e:  # e.g. a pose no rotation matches: the raw message is kept
            self.viewer_errors += 1
            _log.warning("no viewer message for %s: %s", type(msg).__name__, e)
            return
        for topic, data in views:
            self._writer.add_message(self._channel(topic, VIEWER_ENCODING), log_time_ns, data, log_time_ns)
            self._pending_bytes += len(data)

    def flush_if_due(self) -> bool:
        """End the chunk in progress if it is full or old enough; True if it did."""
        due = self._pending_bytes >= self.config.chunk_bytes or (
            self._pending_bytes > 0 and self._clock() - self._last_flush >= self.config.flush_interval_s)
        if due:
            self.flush()
        return due

    def flush(self) -> None:
        self._writer.flush()
        self._pending_bytes = 0
        self._last_flush = self._clock()
        self.flushes += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()


@dataclasses.dataclass(frozen=True)
class RecordedMessage:
    topic: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    message_encoding: str


class McapFileError(InputError, ValueError):
    """A file that is not a session MCAP file, or is damaged before its end."""


# what reading a record that a crash cut short raises, from the reader or the decompressors
_CUT_SHORT = (McapError, struct.error, ValueError, RuntimeError, zstandard.ZstdError)


class RecordingReader:
    """Reads a session MCAP file in file (= receive) order, also while it is written or after
    its writer was killed: then :attr:`complete` is False after reading and the messages are
    those of its complete chunks. Damage before the end raises :class:`McapFileError`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise McapFileError(f"{self.path}: no such MCAP file")
        self.complete: bool | None = None  # known once messages() has run to the end
        self.metadata: dict[str, str] = {}

    def messages(self, topics: Iterable[str] | None = None, *,
                 encodings: Iterable[str] | None = (RAW_ENCODING,)) -> Iterator[RecordedMessage]:
        """Messages of ``topics`` (all if None) on channels of ``encodings`` (the raw streams
        by default; None for every channel, viewer ones included)."""
        wanted = None if topics is None else set(topics)
        wanted_encodings = None if encodings is None else set(encodings)
        channels: dict[int, Channel] = {}
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            try:
                for record in StreamReader(f, validate_crcs=True).records:
                    if isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                        self.metadata = dict(record.metadata)
                    elif isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is None:
                            raise McapFileError(f"{self.path}: message on channel {record.channel_id}, "
                                                "which no channel record declared")
                        if (wanted is None or channel.topic in wanted) and (
                                wanted_encodings is None or channel.message_encoding in wanted_encodings):
                            yield RecordedMessage(channel.topic, record.data, record.log_time, record.publish_time,
                                                  record.sequence, channel.message_encoding)
            except McapFileError:
                raise
            except _CUT_SHORT as e:
                if f.tell() < size:
                    raise McapFileError(f"{self.path}: not a readable MCAP file: {e} "
                                        f"(at byte {f.tell()} of {size})") from e
                self.complete = False
                _log.warning("%s ends inside a record (its writer did not close it): read up to its last "
                             "complete chunk", self.path)
                return
        self.complete = True
