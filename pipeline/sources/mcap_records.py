"""Streams the messages of an MCAP file in log-time order, surviving broken recordings.

The mcap library's readers stop with a bare exception on a truncated file, and do not say where a
corrupt chunk lies. Reading the top-level records here (the container format is a flat list of
``opcode, length, body``) lets slamkit read every complete message up to a cut, name the byte
offset of a damaged chunk, and skip it on request; record bodies are parsed with the mcap library.
"""

from __future__ import annotations

import heapq
import io
import logging
import queue
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import zstandard
from isal.isal_zlib import crc32  # the zlib CRC-32 at about 7x zlib's speed (SIMD)
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Schema, Statistics
from mcap.summary import Summary

from pipeline.errors import BadLogError

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
# Messages of a chunk-less log are held this long in log time to put small disorder right.
_REORDER_WINDOW_NS = 2_000_000_000
_PREFETCH_BATCHES = 2  # chunks read ahead by the reader thread (bounded memory)


@dataclass
class ReadReport:
    """What reading a log met besides messages: where it stopped and what it skipped."""

    messages: int = 0
    truncated_at: int | None = None  # byte offset where the readable log ends, if it was cut
    truncation_reason: str = ""
    skipped_chunks: list[tuple[int, str]] = field(default_factory=list)  # (byte offset, why)
    out_of_order: int = 0  # messages that could not be put in log-time order
    skipped_messages: int = 0  # messages the reader could not read (a bag's, through rosbags)


@dataclass(frozen=True)
class LogMessage:
    """One message with its channel and schema (schema None for schemaless channels)."""

    channel: Channel
    schema: Schema | None
    log_time: int
    publish_time: int
    data: memoryview  # a view into the decompressed chunk; bytes(data) for decoders that need bytes


@dataclass(frozen=True)
class _Batch:
    """Messages read together: a chunk's (all logged at or after ``start_time``) or a lone record's."""

    start_time: int | None
    messages: list[LogMessage]


def _reason(exc: Exception) -> str:
    """What went wrong, also for the mcap library's exceptions without a message (EndOfFile)."""
    return str(exc) or f"a record in it ends early ({type(exc).__name__})"


def check_mcap_path(path: Path) -> None:
    """Raise BadLogError when ``path`` is missing, a directory, empty, or not an MCAP file."""
    if not path.exists():
        raise BadLogError(f"{path}: no such file; check the path")
    if path.is_dir():
        raise BadLogError(f"{path}: is a directory; give the .mcap file inside it")
    size = path.stat().st_size
    if size == 0:
        raise BadLogError(f"{path}: the file is empty (0 bytes); the recording holds nothing")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC[: len(head)] or len(head) < len(MAGIC):
        raise BadLogError(
            f"{path}: not a log slamkit reads (it does not start with the MCAP magic bytes, nor is it a ROS 1 bag, a ROS 2 "
            "bag, a CARMEN log (.clf, .log) or a landmark log (.txt)); check the file"
        )


def read_summary(path: Path) -> Summary | None:
    """The summary section (schemas, channels, statistics) when the file has a readable one."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary()
    except Exception:  # any damage at the end of the file means: no usable summary
        return None


class McapMessageStream:
    """Iterates the messages of one MCAP file; ``report`` tells what was cut or skipped."""

    def __init__(self, path: str | Path, skip_corrupt: bool = False, validate_crcs: bool = True, warn: bool = True) -> None:
        self.path = Path(path)
        self.warn = warn
        check_mcap_path(self.path)
        self.skip_corrupt = skip_corrupt
        self.validate_crcs = validate_crcs
        self.report = ReadReport()
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.statistics: Statistics | None = None
        self._zstd = zstandard.ZstdDecompressor()
        self._heap: list[tuple[int, int, LogMessage]] = []
        self._pushed = 0
        self._produced = 0  # messages handed over by the reader thread
        self._last_emitted = -1
        self._max_seen = -1

    def __iter__(self) -> Iterator[LogMessage]:
        """Messages in log-time order; reading and decompressing run one step ahead in a thread."""
        batches: queue.Queue[_Batch | BaseException | None] = queue.Queue(maxsize=_PREFETCH_BATCHES)
        stop = threading.Event()
        reader = threading.Thread(target=self._produce, args=(batches, stop), name="mcap-reader", daemon=True)
        reader.start()
        try:
            while (batch := batches.get()) is not None:
                if isinstance(batch, BaseException):
                    raise batch
                bound = batch.start_time if batch.start_time is not None else self._max_seen - _REORDER_WINDOW_NS
                yield from self._flush(bound)
                for message in batch.messages:
                    self._push(message)
            yield from self._flush(None)
        finally:
            stop.set()
            while reader.is_alive():  # unblock a reader waiting on a full queue, then let it finish
                try:
                    batches.get(timeout=0.05)
                except queue.Empty:
                    pass
            reader.join()

    def _produce(self, batches: queue.Queue, stop: threading.Event) -> None:
        """The reader thread: every batch of the file, then None (or the exception that stopped it)."""
        try:
            with open(self.path, "rb") as f:
                size = f.seek(0, io.SEEK_END)
                f.seek(len(MAGIC))
                for batch in self._batches(f, size):
                    if stop.is_set():
                        return
                    self._produced += len(batch.messages)
                    batches.put(batch)
            batches.put(None)
        except BaseException as exc:  # handed to the consuming thread, which raises it
            batches.put(exc)

    # -- top level ---------------------------------------------------------------------------
    def _batches(self, f: io.BufferedReader, size: int) -> Iterator[_Batch]:
        offset = len(MAGIC)
        while True:
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                self._truncated(offset, "the file ends without a footer (the recorder was stopped abruptly)")
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            body_offset = offset + _RECORD_HEAD.size
            if length > size - body_offset:
                if not self._ends_with_magic(f, size):
                    self._truncated(offset, f"a record at byte {offset} needs {length} bytes but only "
                                            f"{size - body_offset} remain")
                    return
                raise BadLogError(
                    f"{self.path}: corrupt record header at byte offset {offset} (opcode 0x{opcode:02x}, "
                    f"length {length} beyond the end of the file); the file is damaged, copy or re-record it"
                )
            body = f.read(length)
            if opcode == Opcode.FOOTER:
                return
            if opcode == Opcode.CHUNK:
                batch = self._chunk(memoryview(body), offset)
                if batch is not None:
                    yield batch
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                message = self._top_record(opcode, memoryview(body), offset)
                if message is not None:
                    yield _Batch(None, [message])
            elif opcode == Opcode.STATISTICS:
                self.statistics = Statistics.read(ReadDataStream(io.BytesIO(body)))
            offset = body_offset + length

    def _top_record(self, opcode: int, body: memoryview, offset: int) -> LogMessage | None:
        """A schema, channel or message record outside chunks; a damaged one is a clear error (or,
        with ``skip_corrupt``, skipped and counted like a damaged chunk)."""
        try:
            return self._inner_record(opcode, body, offset)
        except (ValueError, struct.error, UnicodeDecodeError, McapError) as exc:  # McapError: a record cut short
            what = "schema" if opcode == Opcode.SCHEMA else "channel" if opcode == Opcode.CHANNEL else "message"
            if not self.skip_corrupt:
                raise BadLogError(f"{self.path}: corrupt {what} record at byte offset {offset}: {_reason(exc)}; pass "
                                  "--skip-corrupt to skip damaged records and read the rest") from exc
            self.report.skipped_chunks.append((offset, f"{what} record: {_reason(exc)}"))
            return None

    def _ends_with_magic(self, f: io.BufferedReader, size: int) -> bool:
        here = f.tell()
        f.seek(max(0, size - len(MAGIC)))
        tail = f.read(len(MAGIC))
        f.seek(here)
        return tail == MAGIC

    def _truncated(self, offset: int, reason: str) -> None:
        self.report.truncated_at = offset
        self.report.truncation_reason = reason
        if self.warn:
            log.warning(
                "%s: truncated log: read %d complete messages; stopped at byte %d: %s",
                self.path, self._produced, offset, reason,
            )

    # -- chunks ------------------------------------------------------------------------------
    def _chunk(self, body: memoryview, offset: int) -> _Batch | None:
        """The messages of one chunk, checked; None when it is corrupt and skipping is on."""
        try:
            start_time, _end_time, uncompressed_size, uncompressed_crc = _CHUNK_HEAD.unpack_from(body, 0)
            pos = _CHUNK_HEAD.size
            (name_len,) = struct.unpack_from("<I", body, pos)
            compression = bytes(body[pos + 4 : pos + 4 + name_len]).decode()
            pos += 4 + name_len
            (records_len,) = struct.unpack_from("<Q", body, pos)
            compressed = body[pos + 8 : pos + 8 + records_len]
            if len(compressed) != records_len:
                raise ValueError(f"chunk says {records_len} bytes of records, holds {len(compressed)}")
            data = self._decompress(compression, compressed, uncompressed_size)
            if len(data) != uncompressed_size:
                raise ValueError(f"decompressed to {len(data)} bytes, the chunk says {uncompressed_size}")
            if self.validate_crcs and uncompressed_crc != 0:
                crc = crc32(data)
                if crc != uncompressed_crc:
                    raise ValueError(f"CRC mismatch (stored 0x{uncompressed_crc:08x}, computed 0x{crc:08x})")
            messages = list(self._chunk_records(memoryview(data), offset))
        except (ValueError, struct.error, zstandard.ZstdError, RuntimeError, UnicodeDecodeError, McapError) as exc:
            if not self.skip_corrupt:
                raise BadLogError(
                    f"{self.path}: corrupt chunk at byte offset {offset}: {_reason(exc)}; pass --skip-corrupt to skip "
                    "damaged chunks and read the rest"
                ) from exc
            self.report.skipped_chunks.append((offset, _reason(exc)))
            if self.warn:
                log.warning("%s: skipped corrupt chunk at byte offset %d: %s", self.path, offset, _reason(exc))
            return None
        return _Batch(start_time, messages)

    def _decompress(self, compression: str, compressed: memoryview, size: int) -> bytes:
        if compression == "":
            return bytes(compressed)
        if compression == "zstd":
            return self._zstd.decompress(compressed, max_output_size=size)
        if compression == "lz4":
            return lz4.frame.decompress(compressed)
        raise BadLogError(f"{self.path}: chunk compression '{compression}' is not supported (zstd, lz4 or none)")

    def _chunk_records(self, data: memoryview, chunk_offset: int) -> Iterator[LogMessage]:
        pos = 0
        end = len(data)
        while pos < end:
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            pos += _RECORD_HEAD.size
            if pos + length > end:
                raise ValueError(f"a record inside the chunk runs {pos + length - end} bytes past its end")
            message = self._inner_record(opcode, data[pos : pos + length], chunk_offset)
            if message is not None:
                yield message
            pos += length

    def _inner_record(self, opcode: int, body: memoryview, offset: int) -> LogMessage | None:
        """Register a schema or channel, or turn a message record into a LogMessage."""
        if opcode == Opcode.MESSAGE:
            channel_id, _sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body, 0)
            channel = self.channels.get(channel_id)
            if channel is None:
                raise ValueError(f"message of unknown channel id {channel_id}")
            schema = self.schemas.get(channel.schema_id) if channel.schema_id else None
            return LogMessage(channel, schema, log_time, publish_time, body[_MESSAGE_HEAD.size :])
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(ReadDataStream(io.BytesIO(body)))
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(ReadDataStream(io.BytesIO(body)))
            self.channels[channel.id] = channel
        return None

    # -- log-time order ------------------------------------------------------------------------
    def _push(self, message: LogMessage) -> None:
        heapq.heappush(self._heap, (message.log_time, self._pushed, message))
        self._pushed += 1
        self._max_seen = max(self._max_seen, message.log_time)

    def _flush(self, before: int | None) -> Iterator[LogMessage]:
        """Emit held messages older than ``before`` (all when None), oldest first."""
        heap = self._heap
        while heap and (before is None or heap[0][0] < before):
            log_time, _, message = heapq.heappop(heap)
            if log_time < self._last_emitted:
                self.report.out_of_order += 1
            self._last_emitted = max(self._last_emitted, log_time)
            self.report.messages += 1
            yield message
