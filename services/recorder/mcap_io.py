"""Writing and reading Pomona MCAP files: channels per key, schemas per message type, damage reporting.

A damaged file (truncated by a crash, bytes flipped on a card) still yields every message before the
damage; then :class:`RecordingDamagedError` says where, in one line.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from proto.v1 import keys
from services.recorder.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, json_schema, schema_name

PROFILE = "pomona"
CHUNK_BYTES = 1024 * 1024  # a 640x480 RGB-D frame is ~1.5 MB: about one frame per chunk, little to lose
# The most a chunk may decompress to when read back (whatever it declares): our chunks hold one 1 MB
# target, or one frame past it (a 1920x1080 RGB-D frame is ~10 MB). Larger is refused as damage.
MAX_CHUNK_BYTES = 32 * 1024 * 1024
U64 = (1 << 64) - 1


class RecordingError(Exception):
    """A recording cannot be read at all (missing, not MCAP)."""


class RecordingDamagedError(RecordingError):
    """Raised after the last readable message of a damaged recording."""

    def __init__(self, path: Path, n_read: int, detail: str) -> None:
        super().__init__(f"{path}: damaged after {n_read} readable message(s): {detail}")
        self.n_read = n_read
        # the count key of the damage: a chunk past the bounds is refused, anything else is damage
        self.reason = "chunk_too_large" if "refused" in detail else "damaged"


class PomonaWriter:
    """An MCAP writer with one channel per bus key and one jsonschema schema per proto message type."""

    def __init__(
        self, path: Path, metadata: dict[str, dict[str, str]] | None = None, force: bool = False
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path
        # An existing recording is never overwritten unless asked (FileExistsError, an OSError).
        self._fh = open(path, "wb" if force else "xb")  # noqa: SIM115 - closed in finish()
        self._writer = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="pomona")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.bytes_written = 0
        self.messages = 0
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, data)
        self._finished = False

    def schema_id(self, cls: type) -> int:
        name = schema_name(cls)
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, json_schema(cls))
        return self._schemas[name]

    def channel_id(self, key: str, schema_id: int | None = None, encoding: str = MESSAGE_ENCODING) -> int:
        cid = self._channels.get(key)
        if cid is None:
            meta: dict[str, str] = {}
            if schema_id is None:
                topic = keys.topic_for_key(key)
                schema_id = self.schema_id(topic.message) if topic is not None else 0
                if topic is not None:
                    meta = {"delivery": topic.delivery.value, "priority": topic.priority}
            cid = self._writer.register_channel(key, encoding, schema_id, meta)
            self._channels[key] = cid
        return cid

    def add(self, key: str, payload: bytes, log_ns: int, publish_ns: int, sequence: int) -> None:
        """ValueError, before anything is written, for a time that is not an MCAP uint64."""
        if not (0 <= log_ns <= U64 and 0 <= publish_ns <= U64):
            raise ValueError(f"log time {log_ns} / publish time {publish_ns} is not a uint64")
        self._writer.add_message(self.channel_id(key), log_ns, payload, publish_ns, sequence & 0xFFFFFFFF)
        self.bytes_written += len(payload)
        self.messages += 1

    @property
    def writer(self):
        return self._writer

    def flush(self) -> None:
        """The open chunk written out and the file on disk (fsync): a power cut loses no more than this."""
        import os

        self._writer.flush()
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def abort(self) -> None:
        """After a failure: finish the file as far as it can be (a valid MCAP up to it), else close it."""
        try:
            self.finish()
        except Exception:
            self._fh.close()

    def finish(self) -> None:
        if not self._finished:
            self._finished = True
            self._writer.finish()
            self._fh.close()


@dataclass
class RecordedMessage:
    key: str
    payload: bytes
    log_ns: int
    publish_ns: int
    sequence: int
    schema: str  # schema name, "" when schemaless


def _open(path: Path):
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    fh = open(path, "rb")  # noqa: SIM115 - closed by the caller's generator
    if fh.read(8) != b"\x89MCAP0\r\n":
        fh.close()
        raise RecordingError(f"{path}: not an MCAP file (bad magic)")
    fh.seek(0)
    return fh


def check_file(path: Path) -> None:
    """:class:`RecordingError` unless ``path`` is a readable file that starts like an MCAP file."""
    _open(Path(path)).close()


def _summary_ok(fh) -> bool:
    from mcap.reader import SeekingReader

    try:
        summary = SeekingReader(fh).get_summary()
        return summary is not None and len(summary.chunk_indexes) > 0
    except Exception:  # no or a damaged footer/summary: read the data section as a stream
        return False
    finally:
        fh.seek(0)


def read_messages(path: Path, topics: list[str] | None = None) -> Iterator[RecordedMessage]:
    """Every message of ``path`` in log-time order (filtered to ``topics`` key expressions, if given).

    Raises :class:`RecordingError` when the file is not a recording and :class:`RecordingDamagedError` after
    the last readable message of a damaged one.
    """
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Message, Schema

    from services.runtime.bus import key_matches

    path = Path(path)
    fh = _open(path)

    def wanted(key: str) -> bool:
        return topics is None or any(key_matches(t, key) or t == key for t in topics)

    n = 0
    try:
        if _summary_ok(fh):
            try:
                _check_chunk_sizes(fh)
            except ChunkTooLargeError as exc:
                raise RecordingDamagedError(path, n, f"refused: {exc}") from None
            except (ValueError, OSError, struct.error, OverflowError) as exc:  # an index past the file
                raise RecordingDamagedError(
                    path, n, f"a damaged chunk index ({type(exc).__name__})"
                ) from None
            reader = SeekingReader(fh, validate_crcs=True)
            try:
                for schema, channel, msg in reader.iter_messages(log_time_order=True):
                    if wanted(channel.topic):
                        n += 1
                        yield RecordedMessage(
                            channel.topic,
                            msg.data,
                            msg.log_time,
                            msg.publish_time,
                            msg.sequence,
                            schema.name if schema else "",
                        )
            except Exception as exc:
                raise RecordingDamagedError(path, n, f"{type(exc).__name__}: {exc}"[:300]) from None
            return
        # No usable summary (truncated, killed): the data section in file order, which for our recorder is
        # log-time order, record by record up to the damage; a chunk cut short still gives the messages
        # whose bytes are all there.
        channels: dict[int, tuple[str, str]] = {}
        schemas: dict[int, str] = {}
        records = _data_records(fh)
        while True:
            try:
                record = next(records, None)
            except _DamageError as exc:
                raise RecordingDamagedError(path, n, str(exc)) from None
            if record is None:
                return
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    raise RecordingDamagedError(path, n, f"a message on unknown channel {record.channel_id}")
                key, schema = channels[record.channel_id]
                if wanted(key):
                    n += 1
                    yield RecordedMessage(
                        key, record.data, record.log_time, record.publish_time, record.sequence, schema
                    )
    finally:
        fh.close()


def _read_record(cls, body: bytes):
    from mcap.data_stream import ReadDataStream
    from mcap.records import Message

    stream = ReadDataStream(io.BytesIO(body))
    return cls.read(stream, len(body)) if cls is Message else cls.read(stream)


def _records_in(buf: bytes, complete: bool) -> Iterator:
    """Schema, Channel and Message records of a chunk's record bytes; a partial ``buf`` (complete=False)
    yields the records that are whole and stops at the first cut one."""
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema

    readers = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.MESSAGE: Message}
    pos = 0
    while pos + 9 <= len(buf):
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        if pos + 9 + length > len(buf):
            if complete:
                raise ValueError(f"a record of {length} bytes overruns its chunk")
            return
        cls = readers.get(opcode)
        if cls is not None:
            yield _read_record(cls, buf[pos + 9 : pos + 9 + length])
        pos += 9 + length


class ChunkTooLargeError(ValueError):
    """A chunk that declares, or decompresses to, more than its own size or :data:`MAX_CHUNK_BYTES`."""


def zstd_bounded(data: bytes, declared: int, complete: bool = True) -> bytes:
    """A chunk's zstd data decompressed to at most ``declared`` bytes (its record's ``uncompressed_size``)
    and :data:`MAX_CHUNK_BYTES`: the frame's own declared size is checked first, then the output is
    read in pieces and stopped past the cap, so a 2 KB frame that says 64 MiB costs nothing.
    ``complete=False``: a chunk cut short, whose output up to the cut is returned."""
    import zstandard

    cap = min(declared, MAX_CHUNK_BYTES) if declared > 0 else MAX_CHUNK_BYTES
    try:
        size = zstandard.frame_content_size(data)
    except zstandard.ZstdError:
        size = -1
    if size > cap:
        raise ChunkTooLargeError(f"a zstd chunk declaring {size} bytes (at most {cap})")
    out = bytearray()
    reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True)
    try:
        while len(out) <= cap:
            piece = reader.read(min(1 << 20, cap + 1 - len(out)))
            if not piece:
                break
            out += piece
    except zstandard.ZstdError:
        if complete:
            raise
    if len(out) > cap:
        raise ChunkTooLargeError(f"a zstd chunk decompressing past {cap} bytes")
    return bytes(out)


def _check_chunk_sizes(fh) -> None:
    """ChunkTooLargeError when any chunk of the summary declares, or its zstd frame declares, more than
    its index's size or :data:`MAX_CHUNK_BYTES` (the mcap library decompresses a chunk uncapped)."""
    import zstandard
    from mcap.reader import SeekingReader

    summary = SeekingReader(fh).get_summary()
    for ci in summary.chunk_indexes:
        if ci.uncompressed_size > MAX_CHUNK_BYTES:
            raise ChunkTooLargeError(
                f"a chunk declaring {ci.uncompressed_size} bytes (at most {MAX_CHUNK_BYTES})"
            )
        if ci.compression != "zstd":
            continue
        fh.seek(ci.chunk_start_offset + 9 + 28)
        (clen,) = struct.unpack("<I", fh.read(4))
        fh.seek(clen + 8, io.SEEK_CUR)
        try:
            size = zstandard.frame_content_size(fh.read(18))
        except zstandard.ZstdError:
            continue  # not even a zstd frame: the reader reports the damage
        if size > ci.uncompressed_size:
            raise ChunkTooLargeError(f"a zstd chunk declaring {size} bytes, its index {ci.uncompressed_size}")
    fh.seek(0)


def _partial_chunk(body: bytes) -> Iterator:
    """The whole records of a chunk record cut short (its tail missing)."""
    head = 8 + 8 + 8 + 4
    if len(body) < head + 4:
        return
    (declared,) = struct.unpack_from("<Q", body, 16)
    (clen,) = struct.unpack_from("<I", body, head)
    compression = body[head + 4 : head + 4 + clen].decode(errors="replace")
    data = body[head + 4 + clen + 8 :]
    if compression == "zstd":
        data = zstd_bounded(data, declared, complete=False)  # ChunkTooLargeError: the caller's damage
    elif compression:
        return  # lz4 frames are not decoded partially here
    yield from _records_in(data, complete=False)


class _DamageError(Exception):
    pass


def _data_records(fh) -> Iterator:
    """Every Schema, Channel and Message of the data section, in file order, then :class:`_DamageError`
    at the first damaged or missing record (nothing after it is trusted)."""
    import zlib

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Message, Schema

    readers = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.MESSAGE: Message}
    fh.seek(8)  # past the magic
    while True:
        offset = fh.tell()
        header = fh.read(9)
        if len(header) < 9:
            raise _DamageError(f"the file ends at byte {offset} without a footer (truncated)")
        opcode, length = struct.unpack("<BQ", header)
        if opcode not in readers and opcode not in (Opcode.CHUNK, Opcode.DATA_END, Opcode.FOOTER):
            end = fh.seek(0, io.SEEK_END)
            if offset + 9 + length > end:
                raise _DamageError(f"a record at byte {offset} is cut short (truncated)")
            fh.seek(offset + 9 + length)  # an attachment, an index...: skipped, never read into memory
            continue
        if length > 2 * MAX_CHUNK_BYTES:
            raise _DamageError(f"a record at byte {offset} declares {length} bytes: refused")
        body = fh.read(length)
        if len(body) < length:
            if opcode == Opcode.CHUNK:
                try:
                    partial = list(_partial_chunk(body))
                except ChunkTooLargeError as exc:
                    raise _DamageError(f"the chunk at byte {offset} is refused: {exc}") from None
                yield from partial
            raise _DamageError(
                f"a record at byte {offset} is cut short (truncated: {len(body)} of {length} bytes)"
            )
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return  # every message is in; only the summary is missing or damaged
        if opcode in readers:
            yield _read_record(readers[opcode], body)
        elif opcode == Opcode.CHUNK:
            try:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                if chunk.compression == "zstd":
                    data = zstd_bounded(chunk.data, chunk.uncompressed_size)
                elif chunk.compression == "lz4":
                    import lz4.frame

                    data = lz4.frame.decompress(chunk.data)
                else:
                    data = chunk.data
                if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                    raise ValueError("CRC mismatch")
                records = list(_records_in(data, complete=True))
            except ChunkTooLargeError as exc:
                raise _DamageError(f"the chunk at byte {offset} is refused: {exc}") from None
            except Exception as exc:
                raise _DamageError(
                    f"the chunk at byte {offset} is corrupt ({type(exc).__name__}: {exc})"[:300]
                ) from None
            yield from records


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The file's metadata records by name (empty for a file without a summary)."""
    from mcap.reader import SeekingReader

    fh = _open(Path(path))
    try:
        return {md.name: dict(md.metadata) for md in SeekingReader(fh).iter_metadata()}
    except Exception:
        return {}
    finally:
        fh.close()


def configs_metadata(configs: dict[str, object]) -> dict[str, str]:
    """``{service: config dataclass}`` -> the JSON strings stored in the ``configs`` metadata record."""
    import dataclasses

    return {name: json.dumps(dataclasses.asdict(cfg)) for name, cfg in configs.items()}
