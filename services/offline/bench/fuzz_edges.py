"""Fuzz the edges where Pomona meets other software (issue 45): ``pomona bench fuzz --edges``.

Each edge is driven with Hypothesis through the code a service runs on it:

- ``ros2_camera_info``, ``ros2_image``: CameraInfo and Image messages (any K, D, size, encoding, step,
  bytes), serialised to CDR, into the ROS 2 camera source's callbacks (``Ros2Source._guard``);
- ``ros2_compressed``: CompressedImage (real JPEG/PNG bytes mutated: sizes patched in the header, cut,
  flipped, formats that lie) into the compressed source's callback and ``decode_compressed``;
- ``link_frame``: compressed Frames (mutated JPEG and zstd, any intrinsics) into ``image_transport.decompress``;
- ``mcap_reader``: recordings (a real one mutated: flips, cuts, patched lengths, zstd bombs) into
  ``mcap_io.read_messages``;
- ``recorder``: any message (the golden fixtures, mutated as ``pomona bench fuzz`` does) into the
  recorder's writer (``Recorder._write`` on a real MCAP file).

A crash is an exception the edge's contract does not allow (the source: anything it counts as
``unusable``, its bug net, or anything escaping a callback; decompress: not a DecodeError; the reader: not
a RecordingError; the writer: anything). Reports per edge inputs and crashes, and the peak RSS:

  pomona bench fuzz --edges --minutes 5 --out docs/bench/fuzz-edges.json
"""

from __future__ import annotations

import dataclasses
import json
import resource
import struct
import tempfile
import time
import traceback
from pathlib import Path

EDGES = ("ros2_camera_info", "ros2_image", "ros2_compressed", "link_frame", "mcap_reader", "recorder")


class _TimeUp(BaseException):
    """Ends the Hypothesis run when the time is up (a BaseException: never taken for a failure)."""


def peak_rss_mb() -> float:
    """This process's peak RSS (VmHWM: its own memory map's). ``ru_maxrss`` is not: Linux keeps across an
    exec the high-water mark of the memory the process was forked with, so a fuzzer started from a big
    parent (a test run) reported the parent's size."""
    try:
        with open("/proc/self/status") as f:
            hwm = next(line for line in f if line.startswith("VmHWM:"))
        return round(int(hwm.split()[1]) / 1024, 1)
    except (OSError, StopIteration, ValueError):
        return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


class Edges:
    """The real components each edge runs through, built once."""

    def __init__(self, work: Path) -> None:
        import cv2
        import numpy as np

        from proto.v1 import keys
        from services.camera_ingest.ros2_source import Ros2Source, Ros2SourceConfig
        from services.recorder.mcap_io import PomonaWriter
        from services.recorder.record import Recorder
        from services.ros2_bridge.convert import RosTypes
        from services.runtime.bus import FakeBus
        from services.runtime.image_transport import FrameCodec, LinkCompression

        self.work = work
        self.types = RosTypes("jazzy")
        cfg = Ros2SourceConfig(timeout_s=0.01)
        self.source = Ros2Source(cfg, bus=FakeBus())
        self.csource = Ros2Source(dataclasses.replace(cfg, color_compressed=True), bus=FakeBus())
        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (48, 64, 3), np.uint8)
        self.jpeg = cv2.imencode(".jpg", img)[1].tobytes()
        self.png = cv2.imencode(".png", img)[1].tobytes()
        self.others = [cv2.imencode(e, img)[1].tobytes() for e in (".bmp", ".tiff", ".webp")]
        from proto.v1 import messages as m

        frame = m.Frame(
            header=m.make_header(m.Frame.SCHEMA, "r", "c", 1, time.time_ns()),
            color=img,
            depth=rng.integers(300, 2000, (48, 64)).astype(np.uint16),
            intrinsics=m.CameraIntrinsics(fx=60.0, fy=60.0, cx=32, cy=24, width=64, height=48),
        )
        self.link = FrameCodec(LinkCompression(compress="always")).compress(frame)
        from services.runtime.paths import REPO_ROOT

        # the golden fixtures (as pomona bench fuzz's corpus; not imported from it: fuzz.py dispatches here)
        self.corpus = [
            p.read_bytes() for p in sorted((REPO_ROOT / "tests/fixtures/proto_v1").glob("*.msgpack"))
        ]
        rec_path = work / "seed.mcap"
        w = PomonaWriter(rec_path, {"pomona": {"part": "0"}}, force=True)
        for i, payload in enumerate(self.corpus[:6]):
            w.add(keys.DROPPED.key("r", "c"), payload, i + 1, i + 1, i)
        w.add(keys.DROPPED.key("r", "c"), bytes(1 << 20), 9, 9, 9)  # a compressible chunk
        w.finish()
        self.mcap = rec_path.read_bytes()
        self.recorder = Recorder(FakeBus(), work / "rec.mcap", force=True)
        self.recorder._open_next()
        self.rec_keys = [t.key("r", "c") for t in (keys.DROPPED, keys.GRASPS)] + [
            keys.FRAME.worker_key("r", "c", "recognition-0"),
            "pomona/r/c/unknown/v1",
        ]

    def close(self) -> None:
        self.source.close()
        self.csource.close()
        self.recorder._writer.finish()


def _ros_msgs():
    from rosbags.typesys.stores.ros2_jazzy import builtin_interfaces__msg__Time as Time
    from rosbags.typesys.stores.ros2_jazzy import sensor_msgs__msg__CameraInfo as CameraInfo
    from rosbags.typesys.stores.ros2_jazzy import sensor_msgs__msg__CompressedImage as CompressedImage
    from rosbags.typesys.stores.ros2_jazzy import sensor_msgs__msg__Image as Image
    from rosbags.typesys.stores.ros2_jazzy import sensor_msgs__msg__RegionOfInterest as Roi
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__Header as Header

    return Time, CameraInfo, CompressedImage, Image, Roi, Header


def strategies():
    """(edge, input) pairs, every edge about equally often."""
    from hypothesis import strategies as st

    floats = st.one_of(
        st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, 320.0, 1e300, -1.0])
    )
    sizes = st.one_of(st.integers(0, 5000), st.sampled_from([0, 1, 24, 32, 480, 640, 2**31 - 1, 2**32 - 1]))
    text = st.one_of(
        st.sampled_from(["rgb8", "bgr8", "16UC1", "32FC1", "mono16", "jpeg", "png", "plumb_bob"]),
        st.text(max_size=40),
    )
    mutation = st.lists(st.tuples(st.integers(0, 2**20), st.integers(0, 255)), max_size=8)
    cut = st.one_of(st.none(), st.integers(0, 2**20))
    return st.one_of(
        st.tuples(
            st.just("ros2_camera_info"),
            st.tuples(
                st.lists(floats, min_size=0, max_size=12), st.lists(floats, max_size=20), sizes, sizes, text
            ),
        ),
        st.tuples(
            st.just("ros2_image"),
            st.tuples(
                st.booleans(),
                text,
                sizes,
                sizes,
                sizes,
                st.booleans(),
                st.binary(max_size=4096),
                st.integers(0, 2**40),
            ),
        ),
        st.tuples(
            st.just("ros2_compressed"),
            st.tuples(st.integers(0, 6), text, mutation, cut, st.tuples(sizes, sizes)),
        ),
        st.tuples(
            st.just("link_frame"), st.tuples(mutation, cut, mutation, cut, sizes, sizes, st.booleans())
        ),
        st.tuples(
            st.just("mcap_reader"), st.tuples(mutation, cut, st.integers(0, 3), st.integers(0, 2**64 - 1))
        ),
        st.tuples(
            st.just("recorder"),
            st.tuples(
                st.integers(0, 10**6), mutation, cut, st.integers(0, 3), st.integers(-(2**63), 2**64 - 1)
            ),
        ),
    )


def _mutate(data: bytes, flips, cut) -> bytes:
    b = bytearray(data)
    for pos, val in flips:
        if b:
            b[pos % len(b)] = val
    if cut is not None and b:
        b = b[: cut % (len(b) + 1)]
    return bytes(b)


def _patch_size(data: bytes, h: int, w: int) -> bytes:
    """A JPEG's SOF or a PNG's IHDR saying (h, w): a small image that claims to be large."""
    b = bytearray(data)
    if b[:2] == b"\xff\xd8":
        i = b.find(b"\xff\xc0")
        if i > 0:
            b[i + 5 : i + 9] = struct.pack(">HH", h & 0xFFFF, w & 0xFFFF)
    elif b[:4] == b"\x89PNG":
        b[16:24] = struct.pack(">II", w & 0xFFFFFFFF, h & 0xFFFFFFFF)
    return bytes(b)


def run_one(e: Edges, edge: str, x) -> None:
    """One input through its edge; raises only on a crash (what the edge's contract does not allow)."""
    import numpy as np

    from proto.errors import DecodeError
    from services.camera_ingest import ros2_source as rs
    from services.recorder.mcap_io import RecordingError, read_messages
    from services.runtime.image_transport import decompress

    Time, CameraInfo, CompressedImage, Image, Roi, Header = _ros_msgs()
    header = Header(Time(int(time.time()), 0), "camera_color_optical_frame")

    def through(src, msgtype, msg, topic) -> None:
        before = src.rejected["unusable"]
        try:
            payload = e.types.serialize(msg, msgtype)
        except Exception:  # not serialisable (a size over uint32): not an input the wire can carry
            return
        src._guard(msgtype, getattr(src, topic))("fuzz", payload)
        if src.rejected["unusable"] != before:
            raise RuntimeError(f"the source counted it unusable: {src.last_rejection}")

    if edge == "ros2_camera_info":
        k, d, w, h, model = x
        k = (k + [0.0] * 9)[:9] if len(k) >= 9 or len(k) % 2 else k  # sometimes not 9
        msg = CameraInfo(header, h & 0xFFFFFFFF, w & 0xFFFFFFFF, model, np.array(d, float), np.array(k, float),
                         np.zeros(9), np.zeros(12), 0, 0, Roi(0, 0, 0, 0, False))  # fmt: skip
        through(e.source, rs.CAMERA_INFO, msg, "_on_info")
    elif edge == "ros2_image":
        depth, enc, h, w, step, big, data, stamp = x
        data = np.frombuffer(data, np.uint8)
        if big and w and h <= 64 and w * h * 4 <= 1 << 16:  # a consistent size now and then
            step = w * (4 if "32" in enc else 2 if "16" in enc else 3)
            data = np.zeros(h * step, np.uint8)
        msg = Image(Header(Time(stamp // 10**9 % 2**31, stamp % 10**9), "camera_color_optical_frame"),
                    h & 0xFFFFFFFF, w & 0xFFFFFFFF, enc, big, step & 0xFFFFFFFF, data)  # fmt: skip
        through(e.source, rs.IMAGE, msg, "_on_depth" if depth else "_on_color")
    elif edge == "ros2_compressed":
        which, fmt, flips, cut, (h, w) = x
        base = ([e.jpeg, e.png, *e.others, e.jpeg, e.png])[which]
        if which >= 5:
            base = _patch_size(base, h, w)
        data = _mutate(base, flips, cut)
        msg = CompressedImage(
            header, fmt if which < 5 else ("jpeg" if which == 5 else "png"), np.frombuffer(data, np.uint8)
        )
        through(e.csource, rs.COMPRESSED_IMAGE, msg, "_on_compressed")
        try:
            rs.decode_compressed(msg, (640, 480))
        except rs.UnusableMessageError:
            pass
    elif edge == "link_frame":
        jf, jc, zf, zc, w, h, lie = x
        from proto.v1 import messages as m

        f = e.link
        intr = f.intrinsics
        if lie:
            try:
                intr = dataclasses.replace(intr, width=max(1, w % 8193), height=max(1, h % 8193))
            except ValueError:
                return
        jpeg = _mutate(f.color_jpeg.tobytes(), jf, jc)
        z = _mutate(f.depth_zstd.tobytes(), zf, zc)
        frame = dataclasses.replace(f, intrinsics=intr, color_jpeg=np.frombuffer(jpeg, np.uint8),
                                    depth_zstd=np.frombuffer(z, np.uint8))  # fmt: skip
        assert isinstance(frame, m.Frame)
        try:
            decompress(frame, (640, 480))
        except DecodeError:
            pass
    elif edge == "mcap_reader":
        flips, cut, how, value = x
        data = bytearray(e.mcap)
        if how == 1 and len(data) > 60:  # a record's length patched
            pos = 8 + value % (len(data) - 17)
            data[pos + 1 : pos + 9] = struct.pack("<Q", value)
        elif how == 2:  # a chunk's uncompressed size patched
            i = data.find(b"zstd")
            if i > 28:
                data[i - 16 : i - 8] = struct.pack("<Q", value)
        path = e.work / "fuzz.mcap"
        path.write_bytes(_mutate(bytes(data), flips, cut))
        try:
            for _ in read_messages(path):
                pass
        except RecordingError:
            pass
    elif edge == "recorder":
        i, flips, cut, which, log_ns = x
        payload = _mutate(e.corpus[i % len(e.corpus)], flips, cut)
        e.recorder._write(e.rec_keys[which], payload, log_ns & ((1 << 63) - 1))


def fuzz_edges(minutes: float, seed: int = 0, max_crashes: int = 20) -> dict:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hseed

    stats: dict = {"edges": {k: {"inputs": 0, "crashes": 0} for k in EDGES}, "crashes": 0, "examples": []}
    deadline = time.monotonic() + minutes * 60
    with tempfile.TemporaryDirectory(prefix="pomona-fuzz-edges-") as tmp:
        e = Edges(Path(tmp))

        @hseed(seed)
        @settings(max_examples=10**9, deadline=None, database=None, suppress_health_check=list(HealthCheck),
                  phases=["generate"])  # fmt: skip
        @given(strategies())
        def one(case) -> None:
            if time.monotonic() > deadline or stats["crashes"] >= max_crashes:
                raise _TimeUp
            edge, x = case
            stats["edges"][edge]["inputs"] += 1
            try:
                run_one(e, edge, x)
            except Exception:
                stats["edges"][edge]["crashes"] += 1
                stats["crashes"] += 1
                if len(stats["examples"]) < max_crashes:
                    stats["examples"].append(
                        {"edge": edge, "input": repr(x)[:2000], "traceback": traceback.format_exc(limit=8)}
                    )

        t0 = time.monotonic()
        try:
            one()
        except _TimeUp:
            pass
        e.close()
    stats["seconds"] = round(time.monotonic() - t0, 1)
    stats["peak_rss_mb"] = peak_rss_mb()
    stats["seed"] = seed
    return stats


def run(args) -> int:
    if args.minutes <= 0:
        print("pomona bench fuzz --edges: --minutes must be > 0")
        return 2
    stats = fuzz_edges(args.minutes, args.seed, args.max_crashes)
    per = ", ".join(f"{k} {v['inputs']} ({v['crashes']} crashes)" for k, v in stats["edges"].items())
    print(
        f"fuzzed the edges for {stats['seconds']} s: {per}; {stats['crashes']} crashes, peak RSS {stats['peak_rss_mb']} MB"
    )
    for ex in stats["examples"][:3]:
        print(f"crash at {ex['edge']} on {ex['input'][:200]}\n{ex['traceback']}")
    out = args.out or args.json
    if out:
        Path(out).write_text(json.dumps(stats, indent=2) + "\n")
    return 1 if stats["crashes"] else 0
