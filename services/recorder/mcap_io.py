"""Writing and reading Pomona MCAP files: channels per key, schemas per message type, damage reporting.

A damaged file (truncated by a crash, bytes flipped on a card) still yields every message before the
damage; then :class:`RecordingDamagedError` says where, in one line.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from proto.v1 import keys
from services.recorder.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, json_schema, schema_name

PROFILE = "pomona"
CHUNK_BYTES = 1024 * 1024  # a 640x480 RGB-D frame is ~1.5 MB: about one frame per chunk, little to lose


class RecordingError(Exception):
    """A recording cannot be read at all (missing, not MCAP)."""


class RecordingDamagedError(RecordingError):
    """Raised after the last readable message of a damaged recording."""

    def __init__(self, path: Path, n_read: int, detail: str) -> None:
        super().__init__(f"{path}: damaged after {n_read} readable message(s): {detail}")
        self.n_read = n_read


class PomonaWriter:
    """An MCAP writer with one channel per bus key and one jsonschema schema per proto message type."""

    def __init__(self, path: Path, metadata: dict[str, dict[str, str]] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path
        self._fh = open(path, "wb")  # noqa: SIM115 - closed in finish()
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
        self._writer.add_message(self.channel_id(key), log_ns, payload, publish_ns, sequence & 0xFFFFFFFF)
        self.bytes_written += len(payload)
        self.messages += 1

    @property
    def writer(self):
        return self._writer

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
    from mcap.stream_reader import StreamReader

    from services.runtime.bus import key_matches

    path = Path(path)
    fh = _open(path)

    def wanted(key: str) -> bool:
        return topics is None or any(key_matches(t, key) or t == key for t in topics)

    n = 0
    try:
        if _summary_ok(fh):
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
        # log-time order, up to the first damaged record.
        from mcap.records import Channel, Footer, Message, Schema

        schemas: dict[int, str] = {}
        channels: dict[int, str] = {}
        try:
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                elif isinstance(record, Message):
                    key, schema = channels[record.channel_id]
                    if wanted(key):
                        n += 1
                        yield RecordedMessage(
                            key, record.data, record.log_time, record.publish_time, record.sequence, schema
                        )
                elif isinstance(record, Footer):
                    return
        except Exception as exc:
            detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            raise RecordingDamagedError(
                path, n, f"{detail} (the file is truncated or corrupt)"[:300]
            ) from None
        raise RecordingDamagedError(path, n, "the file ends without a footer (truncated)")
    finally:
        fh.close()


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
