"""The recorder and the MCAP reader under hostile input (issue 45): a stamp that is not a uint64 is
counted and the recording goes on; any writer failure ends the recording cleanly and `pomona record`
exits non-zero; a recording is never overwritten without --force; flushes reach the disk; a chunk that
declares (or decompresses to) more than its bound is refused, whole or cut short."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap", reason="the mcap package is needed: pip install -e '.[dev]'")

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.recorder import mcap_io
from services.recorder.mcap_io import RecordingDamagedError, read_messages
from services.recorder.record import Recorder
from services.runtime.bus import FakeBus

ROBOT, CAMERA = "harvester1", "cam0"
KEY = keys.DROPPED.key(ROBOT, CAMERA)


def dropped(fid: int, pub_ns: int = 1_700_000_000_000_000_000) -> bytes:
    trail = [m.StageStamp(stage="recognition", instance="r-0", recv_ns=1, pub_ns=pub_ns)]
    header = m.make_header(m.FrameDropped.SCHEMA, ROBOT, CAMERA, fid, 1_700_000_000_000_000_000, trail)
    return codec.encode(m.FrameDropped(header=header, stage="recognition", reason="stale"))


def _record(path: Path, payloads: list[bytes], **kw) -> Recorder:
    bus = FakeBus()
    rec = Recorder(bus, path, **kw)
    rec.start()
    for p in payloads:
        bus.put(keys.DROPPED, KEY, p)
    rec.stop()
    return rec


def test_a_stage_stamp_with_pub_ns_minus_1_is_counted_and_the_recording_goes_on(tmp_path):
    out = tmp_path / "r.mcap"
    rec = _record(out, [dropped(0), dropped(1), dropped(2, pub_ns=-1), dropped(3), dropped(4)])
    assert rec.error is None and not rec.failed.is_set()
    assert rec.bad_stamps == {KEY: 1} and rec.summary()["bad_stamps"] == 1
    got = list(read_messages(out))
    assert [g.sequence for g in got] == [0, 1, 2, 3, 4]
    assert got[2].publish_ns == got[2].log_ns  # the log time stands in for the bad stamp


def test_any_writer_failure_ends_the_recording_cleanly_and_is_said(tmp_path, monkeypatch):
    real_add = mcap_io.PomonaWriter.add
    calls = {"n": 0}

    def add(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("a writer bug nobody foresaw")
        return real_add(self, *a, **kw)

    monkeypatch.setattr(mcap_io.PomonaWriter, "add", add)
    out = tmp_path / "r.mcap"
    rec = _record(out, [dropped(i) for i in range(5)])
    assert rec.failed.is_set() and isinstance(rec.error, RuntimeError)
    assert [g.sequence for g in read_messages(out)] == [0, 1]  # a valid file up to the failure
    assert "NOT written" in rec.report()


def test_an_existing_recording_is_not_overwritten_without_force(tmp_path):
    out = tmp_path / "r.mcap"
    _record(out, [dropped(0)])
    with pytest.raises(FileExistsError):
        _record(out, [dropped(1)])
    assert [g.sequence for g in read_messages(out)] == [0]
    _record(out, [dropped(7)], force=True)
    assert [g.sequence for g in read_messages(out)] == [7]


def test_pomona_record_refuses_an_existing_file(tmp_path, monkeypatch, capsys):
    from services.cli import build_parser
    from services.recorder import record as record_mod

    out = tmp_path / "r.mcap"
    out.write_bytes(b"precious")
    monkeypatch.setattr(record_mod, "open_bus_from_args", lambda args, prog: FakeBus())
    argv = ["record", "--out", str(out), "--duration-s", "0.1"]
    assert record_mod.run(build_parser(argv).parse_args(argv)) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == b"precious"


def test_a_flush_reaches_the_disk(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or real(fd))
    w = mcap_io.PomonaWriter(tmp_path / "f.mcap")
    w.add(KEY, dropped(0), 1, 1, 0)
    w.flush()
    assert synced == [w._fh.fileno()]
    w.finish()


def _bomb(path: Path, n: int = 64 << 20) -> None:
    """A recording of one message of ``n`` zero bytes: its zstd chunk is ~2 KB declaring n bytes."""
    w = mcap_io.PomonaWriter(path)
    w.add(KEY, bytes(n), 1, 1, 0)
    w.finish()
    assert path.stat().st_size < 20_000


def test_a_64_mib_declaring_zstd_chunk_is_refused(tmp_path):
    path = tmp_path / "bomb.mcap"
    _bomb(path)
    with pytest.raises(RecordingDamagedError, match="refused") as err:
        list(read_messages(path))
    assert err.value.reason == "chunk_too_large" and err.value.n_read == 0


def test_a_64_mib_declaring_chunk_is_refused_without_a_summary_whole_or_cut(tmp_path):
    from mcap.opcode import Opcode

    path = tmp_path / "bomb.mcap"
    _bomb(path)
    data = path.read_bytes()
    # The chunk record's end: where the data section's DataEnd starts (no summary read from here on).
    pos = 8
    while data[pos] != Opcode.CHUNK:
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    end = pos + 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    for cut in (end, pos + (end - pos) * 3 // 4):  # the chunk whole (no footer), then cut short
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        with pytest.raises(RecordingDamagedError, match="refused") as err:
            list(read_messages(tmp_path / "cut.mcap"))
        assert err.value.reason == "chunk_too_large"


def test_a_chunk_whose_frame_declares_more_than_its_index_is_refused(tmp_path):
    """A crafted file: the chunk index says 100 bytes, the zstd frame inside says 64 MiB."""
    import zstandard

    z = zstandard.ZstdCompressor().compress(bytes(64 << 20))
    with pytest.raises(mcap_io.ChunkTooLargeError):
        mcap_io.zstd_bounded(z, 100)
    with pytest.raises(mcap_io.ChunkTooLargeError):
        mcap_io.zstd_bounded(z[:1000], 100, complete=False)
    nosize = zstandard.ZstdCompressor(write_content_size=False).compress(bytes(64 << 20))
    with pytest.raises(mcap_io.ChunkTooLargeError, match="past"):
        mcap_io.zstd_bounded(nosize, 1 << 20)
    assert mcap_io.zstd_bounded(zstandard.ZstdCompressor().compress(b"abc"), 3) == b"abc"
    assert np.frombuffer(
        mcap_io.zstd_bounded(nosize[: len(nosize) // 2], 64 << 20, complete=False), np.uint8
    ).size


def test_a_chunk_index_pointing_past_the_file_is_damage_not_a_crash(tmp_path):
    """Found by `pomona bench fuzz --edges`: a summary whose chunk offset is absurd raised ValueError."""
    from mcap.reader import SeekingReader

    path = tmp_path / "r.mcap"
    _record(path, [dropped(0)])
    data = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        ci = SeekingReader(fh).get_summary().chunk_indexes[0]
    pos = data.rfind(ci.chunk_start_offset.to_bytes(8, "little"))  # the index's chunk_start_offset
    for bad in (2**63 + 5, 2**40):
        data[pos : pos + 8] = bad.to_bytes(8, "little")
        (tmp_path / "bad.mcap").write_bytes(bytes(data))
        with pytest.raises(RecordingDamagedError):
            list(read_messages(tmp_path / "bad.mcap"))
