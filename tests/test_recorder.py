"""pomona record/replay storage: raw bytes, channels, schemas, gaps, splitting, damaged files (FakeBus)."""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest

pytest.importorskip("mcap", reason="the mcap package is needed: pip install -e '.[dev]'")

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.camera_ingest.config import McapSourceConfig
from services.camera_ingest.sources import McapSource, SourceError
from services.recorder.mcap_io import (
    RecordingDamagedError,
    RecordingError,
    read_messages,
    read_metadata,
)
from services.recorder.record import Recorder, effective_configs
from services.runtime.bus import FakeBus
from services.runtime.config import ConfigError

ROBOT, CAMERA = "harvester1", "cam0"


def make_frame(frame_id: int, h: int = 480, w: int = 640) -> m.Frame:
    rng = np.random.default_rng(frame_id)
    T_base_camera = np.eye(4)
    T_base_camera[:3, 3] = (0.1 * frame_id, 0.0, 1.0)  # a camera on a moving platform
    stamp = 1_700_000_000_000_000_000 + frame_id * 200_000_000
    trail = [m.StageStamp(stage="camera_ingest", instance="c-0", recv_ns=stamp, pub_ns=stamp + 5_000_000)]
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, ROBOT, CAMERA, frame_id, stamp, trail),
        color=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),  # noise: chunks compress honestly
        depth=rng.integers(300, 2000, (h, w), dtype=np.uint16),
        intrinsics=m.CameraIntrinsics(fx=615.0, fy=615.0, cx=w / 2, cy=h / 2, width=w, height=h),
        T_base_camera=T_base_camera,
    )


def make_dropped(frame_id: int) -> m.FrameDropped:
    header = m.make_header(m.FrameDropped.SCHEMA, ROBOT, CAMERA, frame_id, 1_700_000_000_000_000_000)
    return m.FrameDropped(header=header, stage="recognition", reason="stale")


def record(path: Path, frame_ids, **kwargs) -> tuple[Recorder, list[tuple[str, bytes]]]:
    bus = FakeBus()
    rec = Recorder(bus, path, metadata={"pomona": {"git_revision": "test"}}, **kwargs)
    rec.start()
    sent = []
    for fid in frame_ids:
        for topic, msg, key in (
            (keys.FRAME, make_frame(fid), keys.FRAME.worker_key(ROBOT, CAMERA, "recognition-0")),
            (keys.DROPPED, make_dropped(fid), keys.DROPPED.key(ROBOT, CAMERA)),
        ):
            payload = codec.encode(msg)
            bus.put(topic, key, payload)
            sent.append((key, payload))
    rec.stop()
    return rec, sent


def test_messages_are_stored_raw_in_order_with_header_times(tmp_path):
    rec, sent = record(tmp_path / "s.mcap", range(6))
    got = list(read_messages(tmp_path / "s.mcap"))
    assert [(g.key, g.payload) for g in got] == sent  # bytes unchanged, order kept
    frames = [g for g in got if keys.topic_for_key(g.key) is keys.FRAME]
    assert [g.sequence for g in frames] == list(range(6))
    for g in frames:
        header = codec.decode(g.payload, m.Frame).header
        assert g.publish_ns == header.trail[-1].pub_ns
        assert g.schema == "pomona.Frame"
    assert all(a.log_ns <= b.log_ns for a, b in itertools.pairwise(got))
    assert rec.summary() == {
        "channels": {
            keys.DROPPED.key(ROBOT, CAMERA): 6,
            keys.FRAME.worker_key(ROBOT, CAMERA, "recognition-0"): 6,
        },
        "missed": 0,
        "gaps": {
            "lives_kept": 1,
            "lives_kept_by_camera": {f"{ROBOT}/{CAMERA}": 1},
            "lives_retired": 0,
            "refused": {},
            "cameras": {f"{ROBOT}/{CAMERA}": {"missed": 0, "recorded": 6, "lives": 1}},
        },
        "dropped_behind": 0,
        "beyond_max_keys": 0,
    }


def test_schemas_are_json_schemas_and_the_file_names_its_revision_and_configs(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    bus = FakeBus()
    rec = Recorder(
        bus, path, metadata={"pomona": {"git_revision": "abc123"}, "configs": effective_configs(None)}
    )
    rec.start()
    bus.put(keys.FRAME, keys.FRAME.key(ROBOT, CAMERA), codec.encode(make_frame(0, 8, 8)))
    rec.stop()
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        (channel,) = summary.channels.values()
        schema = summary.schemas[channel.schema_id]
        assert (channel.message_encoding, schema.encoding, schema.name) == (
            "msgpack",
            "jsonschema",
            "pomona.Frame",
        )
        jsonschema.Draft202012Validator.check_schema(json.loads(schema.data))
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    meta = read_metadata(path)
    assert meta["pomona"]["git_revision"] == "abc123"
    assert json.loads(meta["configs"]["camera_ingest"])["rate_hz"] == 5.0
    assert json.loads(effective_configs(None, ["camera_ingest.rate_hz=8"])["camera_ingest"])["rate_hz"] == 8.0
    with pytest.raises(ConfigError, match=r"SERVICE\.KEY=VALUE"):
        effective_configs(None, ["rate_hz=8"])


def test_a_recorder_killed_outright_leaves_all_but_its_last_second_readable(tmp_path):
    bus = FakeBus()
    rec = Recorder(bus, tmp_path / "live.mcap")
    rec.start()
    sent = []
    for fid in range(3):
        payload = codec.encode(make_dropped(fid))  # small messages: no chunk fills up by itself
        bus.put(keys.DROPPED, keys.DROPPED.key(ROBOT, CAMERA), payload)
        sent.append(payload)
    time.sleep(2.0)  # the writer flushes when idle (and at least every second)
    got = []
    with pytest.raises(RecordingDamagedError, match="without a footer"):  # as if the process died now
        for g in read_messages(tmp_path / "live.mcap"):
            got.append(g.payload)
    rec.stop()
    assert got == sent


def test_missed_frames_are_counted_per_camera(tmp_path):
    rec, _ = record(tmp_path / "s.mcap", [0, 1, 4, 5, 9])
    assert rec.summary()["missed"] == 5  # 2, 3, 6, 7, 8
    assert "missed frames harvester1/cam0: 5" in rec.report()


def test_the_codec_s_header_reader_is_the_decoder_s_header():
    from proto.errors import DecodeError
    from services.recorder.record import header_of

    for msg in (make_frame(3), make_dropped(4)):
        payload = codec.encode(msg)
        assert codec.decode_header(payload, m.Header) == codec.decode(payload, type(msg)).header
        assert header_of(payload) == msg.header
    for bad in (b"\x93\x01garbage\xff", codec.encode(make_frame(1))[:-10], b"\x81\xa1x\x01"):
        with pytest.raises(DecodeError):
            codec.decode_header(bad, m.Header)
        assert header_of(bad) is None


def test_frame_gaps_are_bounded_and_per_camera_life():
    from services.recorder.record import FrameGaps

    gaps = FrameGaps(window=64)
    for fid in range(20_000):  # a long season: memory stays a span, a count and the last 64 ids
        if fid % 1000 != 7:
            gaps.add("h/cam0", fid, epoch=1)
    for fid in range(50):  # the camera restarted from id 0 in a new life: no gap, no repeat
        gaps.add("h/cam0", fid, epoch=2)
    gaps.add("h/cam0", 49, epoch=2)  # a repeat is not a frame
    life = gaps.lives[("h/cam0", 1)]
    assert len(life.recent) == 64 // 8  # a bitmap of the window, whatever the ids
    assert gaps.by_camera() == {"h/cam0": (20, 20_000 - 20 + 50, 2)}


def test_frame_gaps_bound_lives_per_camera_and_absurd_jumps():
    """Invented epochs (100k took 119 MB) cost at most the lives' bound (the retired ones stay in the totals), and ids
    0 and 2**62 in one life report no 4.6e18 missed frames: the jump is refused and counted."""
    import tracemalloc

    from services.recorder.record import FrameGaps

    gaps = FrameGaps(window=4096, max_lives_per_camera=16, max_lives=64)
    for fid in range(100):
        gaps.add("h/cam0", fid, epoch=7)  # the real camera, active throughout
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for epoch in range(10_000):
        gaps.add("h/cam0", 5, epoch=1000 + epoch)
        if epoch % 100 == 0:
            gaps.add("h/cam0", 100 + epoch // 100, epoch=7)
        gaps.add(f"h/x{epoch % 500}", 1, epoch=epoch)  # and many cameras' lives
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert len(gaps.lives) <= 64 and grown < 2_000_000, (len(gaps.lives), grown)
    assert ("h/cam0", 7) in gaps.lives  # the active life is never the one retired
    missed, recorded, lives = gaps.by_camera()["h/cam0"]
    assert (missed, lives) == (0, 10_001) and recorded == 100 + 100 + 10_000
    b = gaps.bounds()  # what `pomona record --summary-json` writes
    assert b["lives_kept_by_camera"]["h/cam0"] <= 16 and b["lives_kept"] == len(gaps.lives) <= 64
    assert b["lives_retired"] == 10_001 + 10_000 - b["lives_kept"]
    assert b["cameras"]["h/cam0"] == {"missed": 0, "recorded": recorded, "lives": 10_001}

    jumpy = FrameGaps()
    jumpy.add("h/cam0", 0, epoch=1)
    jumpy.add("h/cam0", 2**62, epoch=1)
    jumpy.add("h/cam0", 1, epoch=1)
    assert jumpy.missed() == 0 and jumpy.refused == {"frame_id_jump": 1}


def test_keys_beyond_the_cap_are_counted_not_recorded(tmp_path, monkeypatch):
    from services.recorder import record as record_mod

    monkeypatch.setattr(record_mod, "MAX_KEYS", 3)
    bus = FakeBus()
    rec = Recorder(bus, tmp_path / "k.mcap")
    rec.start()
    for i in range(5):
        bus.put(keys.DROPPED, f"pomona/{ROBOT}/cam{i}/dropped/v1", codec.encode(make_dropped(i)))
    bus.put(keys.DROPPED, f"pomona/{ROBOT}/cam0/dropped/v1", codec.encode(make_dropped(9)))
    rec.stop()
    assert sorted(rec.channels.values()) == [1, 1, 2] and rec.beyond_max_keys == 2
    assert "not recorded, on keys beyond the first 3: 2" in rec.report()
    assert len(list(read_messages(tmp_path / "k.mcap"))) == 4


def test_a_flood_of_small_messages_is_bounded_by_count_not_only_bytes(tmp_path, monkeypatch):
    """The writer stalls; past MAX_QUEUED_MESSAGES queued, what arrives is dropped and counted (100,000
    small frames once queued 55 MB of Python objects under the 512 MB byte bound)."""
    import threading

    from services.recorder import record as record_mod

    monkeypatch.setattr(record_mod, "MAX_QUEUED_MESSAGES", 5)
    bus = FakeBus()
    rec = Recorder(bus, tmp_path / "q.mcap")
    release = threading.Event()
    write = rec._write
    monkeypatch.setattr(rec, "_write", lambda *a: (release.wait(10), write(*a)))
    rec.start()
    for i in range(20):
        bus.put(keys.DROPPED, keys.DROPPED.key(ROBOT, CAMERA), codec.encode(make_dropped(i)))
    release.set()
    rec.stop()
    # The one the writer holds, and MAX_QUEUED_MESSAGES queued behind it (or the first 5, had it not yet
    # taken one): never more.
    assert sum(rec.channels.values()) in (5, 6) and rec.dropped_behind == 20 - sum(rec.channels.values())
    assert rec.summary()["dropped_behind"] == rec.dropped_behind
    assert f"dropped by the recorder (writer behind): {rec.dropped_behind}" in rec.report()


def test_split_by_bytes_gives_complete_files(tmp_path):
    rec, sent = record(tmp_path / "s.mcap", range(6), max_bytes=3_000_000)  # ~2 frames a file
    assert len(rec.files) >= 3
    assert all(p.name.startswith("s_") for p in rec.files)
    got = [(g.key, g.payload) for p in rec.files for g in read_messages(p)]
    assert got == sent


def test_split_by_seconds_gives_complete_files(tmp_path):
    rec, sent = record(tmp_path / "s.mcap", range(3), max_seconds=1e-3)
    assert len(rec.files) >= 2
    assert [(g.key, g.payload) for p in rec.files for g in read_messages(p)] == sent


def chunk_ends(path: Path) -> list[int]:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        idx = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    return [c.chunk_start_offset + c.chunk_length for c in idx]


def test_a_truncated_file_yields_every_message_before_the_cut_then_one_error_line(tmp_path):
    _, sent = record(tmp_path / "s.mcap", range(8))
    data = (tmp_path / "s.mcap").read_bytes()
    ends = chunk_ends(tmp_path / "s.mcap")
    cut = (ends[4] + ends[5]) // 2  # in the middle of the 6th chunk
    (tmp_path / "cut.mcap").write_bytes(data[:cut])
    got = []
    with pytest.raises(RecordingDamagedError) as err:
        for g in read_messages(tmp_path / "cut.mcap"):
            got.append((g.key, g.payload))
    # A frame fills a chunk: chunk k holds FrameDropped k-1 and frame k. The cut chunk still gives the
    # FrameDropped at its start (its bytes are all there): frames 0-4 and FrameDropped 0-4.
    assert got == sent[:10]
    assert err.value.n_read == len(got)
    assert str(tmp_path / "cut.mcap") in str(err.value) and "\n" not in str(err.value)


def test_any_cut_gives_a_prefix_and_never_less_for_a_longer_file(tmp_path):
    _, sent = record(tmp_path / "s.mcap", range(4))
    data = (tmp_path / "s.mcap").read_bytes()
    previous = 0
    for cut in np.linspace(8, len(data) - 1, 25).astype(int):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        got = []
        try:
            for g in read_messages(tmp_path / "cut.mcap"):
                got.append((g.key, g.payload))
        except RecordingError:
            pass
        assert got == sent[: len(got)] and len(got) >= previous
        previous = len(got)
    assert previous == len(sent)  # cut in the summary only: every message is still there


def test_a_corrupt_chunk_yields_every_message_before_it(tmp_path):
    _, sent = record(tmp_path / "s.mcap", range(8))
    data = bytearray((tmp_path / "s.mcap").read_bytes())
    ends = chunk_ends(tmp_path / "s.mcap")
    middle = (ends[3] + ends[4]) // 2
    data[middle : middle + 64] = bytes(64)
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    got = []
    with pytest.raises(RecordingDamagedError):
        for g in read_messages(tmp_path / "bad.mcap"):
            got.append((g.key, g.payload))
    assert len(got) >= 4 and got == sent[: len(got)]


def test_not_an_mcap_file_is_named(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(read_messages(tmp_path / "x.mcap"))
    with pytest.raises(RecordingError, match="no such recording"):
        list(read_messages(tmp_path / "missing.mcap"))


def test_the_mcap_camera_source_gives_the_recorded_frames(tmp_path):
    record(tmp_path / "s.mcap", range(3))
    src = McapSource(McapSourceConfig(path=str(tmp_path / "s.mcap")))
    for fid in range(3):
        raw = src.read()
        ref = make_frame(fid)
        assert np.array_equal(raw.color, ref.color) and np.array_equal(raw.depth, ref.depth)
        assert raw.intrinsics.fx == ref.intrinsics.fx
        assert np.array_equal(raw.T_base_camera, ref.T_base_camera)  # the recorded odometry goes on
        assert abs(raw.stamp_ns - time.time_ns()) < 5e9  # re-stamped like a live capture
    assert src.read() is None
    with pytest.raises(SourceError, match="no frames of camera other"):
        McapSource(McapSourceConfig(path=str(tmp_path / "s.mcap"), camera="other"))


def test_replay_filters_skips_and_keeps_pace(tmp_path):
    from services.recorder.replay import Replayer

    bus = FakeBus()
    rec = Recorder(bus, tmp_path / "s.mcap")
    rec.start()
    for fid in range(3):
        bus.put(keys.DROPPED, keys.DROPPED.key(ROBOT, CAMERA), codec.encode(make_dropped(fid)))
        time.sleep(0.1)
    bus.put(keys.DROPPED, "pomona/elsewhere/thing", b"not ours")
    rec.stop()

    out = FakeBus()
    got = []
    out.subscribe("pomona/**", lambda k, p: got.append(k))
    r = Replayer(out, tmp_path / "s.mcap", speed=0)
    r.run_once()
    assert (r.sent, r.skipped, r.filtered) == (3, 1, 0) and len(got) == 3

    t0 = time.monotonic()
    paced = Replayer(out, tmp_path / "s.mcap", speed=1.0, topics=["pomona/*/*/dropped/**"])
    paced.run_once()
    assert time.monotonic() - t0 >= 0.2  # the recorded 0.1 s gaps are kept
    assert (paced.sent, paced.skipped, paced.filtered) == (3, 0, 1)


def test_replay_loop_gives_every_later_pass_fresh_frame_identities(tmp_path):
    """--loop: pass 1 is the recording's bytes; pass 2 gives each recorded camera life a new epoch, the
    same for a frame and the messages about it, so a frame ledger sees new frames, not duplicates."""
    from services.recorder.replay import Replayer

    record(tmp_path / "s.mcap", range(3))
    out = FakeBus()
    got: list[tuple[int, str, bytes]] = []
    rep = Replayer(out, tmp_path / "s.mcap", speed=0)
    out.subscribe("pomona/**", lambda k, p: got.append((rep.passes, k, p)))
    rep.run_once()
    rep.run_once()
    recorded = [(msg.key, msg.payload) for msg in read_messages(tmp_path / "s.mcap")]
    assert rep.passes == 2 and rep.sent == 2 * len(recorded) and rep.unrenamed == 0
    assert [(k, p) for n, k, p in got if n == 1] == recorded
    second = [(k, p) for n, k, p in got if n == 2]
    assert [k for k, _ in second] == [k for k, _ in recorded]

    def identity(key: str, payload: bytes) -> tuple[str, int, int]:
        header = codec.decode(payload, keys.topic_for_key(key).message).header
        return keys.topic_for_key(key).name, header.epoch, header.frame_id

    first_ids = {identity(k, p) for k, p in recorded}
    second_ids = {identity(k, p) for k, p in second}
    assert not first_ids & second_ids
    assert len({e for _, e, _ in second_ids}) == 1  # one recorded life: one new epoch for all of it
    assert {(t, f) for t, _, f in second_ids} == {(t, f) for t, _, f in first_ids}
    # A frame ledger listening to the drop notices counts both passes: 2 x 3 frames, none a duplicate.
    from services.runtime.camera_ledgers import CameraLedgers

    ledgers = CameraLedgers(confirm_lives=False)  # no camera in this recording to confirm its lives
    for _, k, p in got:
        if keys.topic_for_key(k) is keys.DROPPED:
            d = codec.decode(p, m.FrameDropped)
            ledgers.resolve(d.header, "dropped", d.stage, d.reason)
    assert ledgers.for_camera(CAMERA).totals() == {"dropped": 6}


def test_a_write_error_stops_the_recorder_and_pomona_record_exits_1(tmp_path, monkeypatch, capsys):
    """Disk full: the writer stops, what arrives later is counted as not written, and `pomona record`
    says so and exits 1 instead of running on as if it recorded."""
    import errno
    import threading

    from services.cli import build_parser
    from services.recorder import mcap_io
    from services.recorder import record as record_mod

    calls = {"n": 0}
    real_add = mcap_io.PomonaWriter.add

    def add(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        return real_add(self, *a, **kw)

    monkeypatch.setattr(mcap_io.PomonaWriter, "add", add)
    bus = FakeBus()
    monkeypatch.setattr(record_mod, "open_bus_from_args", lambda args, prog: bus)
    out = tmp_path / "full.mcap"
    argv = ["record", "--out", str(out), "--summary-json", str(tmp_path / "s.json"), "--duration-s", "30"]
    args = build_parser(argv).parse_args(argv)
    monkeypatch.setattr(record_mod.signal, "signal", lambda *a: None)  # pytest keeps its own handlers
    done = threading.Event()

    def publish() -> None:
        fid = 0
        while not done.is_set() and fid < 2000:
            bus.put(keys.DROPPED, keys.DROPPED.key(ROBOT, CAMERA), codec.encode(make_dropped(fid)))
            fid += 1
            time.sleep(0.01)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        code = record_mod.run(args)  # returns once the writer failed (2000 messages take 20 s)
    finally:
        done.set()
        t.join(5)
    assert code == 1, "pomona record kept running after the write error"
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"pomona record: writing {out}: No space left on device"
    summary = json.loads((tmp_path / "s.json").read_text())
    assert sum(summary["channels"].values()) == 2 and summary["not_written"] >= 1


def test_bench_record_prints_and_writes_its_figures(tmp_path, capsys):
    from services.cli import main

    assert (
        main(["bench", "record", "--frames", "3", "--repeats", "1", "--json", str(tmp_path / "b.json")]) == 0
    )
    res = json.loads((tmp_path / "b.json").read_text())
    assert res["frames"] == 3 and 0 < res["file_mb_per_frame"] < res["frame_mb"]
    assert res["write_frames_per_s"] > 0 and "write (frames/s" in capsys.readouterr().out


def test_replay_topics_match_as_zenoh_does_and_a_bad_expression_is_an_error(tmp_path, capsys):
    """``--topics`` follows Zenoh's rule (``$*`` included; ``a/**/**`` is taken as ``a/**``), and an
    expression Zenoh refuses exits 2 with the reason instead of silently replaying nothing."""
    from services.cli import main
    from services.recorder.replay import Replayer

    bus = FakeBus()
    rec = Recorder(bus, tmp_path / "s.mcap")
    rec.start()
    for fid, camera in enumerate(("cam1", "cam2", "left")):
        bus.put(keys.DROPPED, keys.DROPPED.key(ROBOT, camera), codec.encode(make_dropped(fid)))
    rec.stop()
    out = FakeBus()
    rep = Replayer(out, tmp_path / "s.mcap", speed=0, topics=["pomona/*/cam$*/**"])
    rep.run_once()
    assert (rep.sent, rep.filtered) == (2, 1)
    assert sorted(k.split("/")[2] for k, _ in out.published) == ["cam1", "cam2"]

    assert main(["replay", str(tmp_path / "s.mcap"), "--topics", "pomona//x"]) == 2
    assert "--topics: not a key expression: 'pomona//x'" in capsys.readouterr().err
