"""Record the bus into MCAP: raw msgpack bytes of every message, one channel per key.

Log time is the receive time, publish time the header's last publish stamp (capture time if none), the
sequence the header's frame id. Frames missed by the recorder (gaps in a camera's frame ids) are counted
and printed; SIGTERM/SIGINT finish the file with a valid summary.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from collections import Counter, OrderedDict
from pathlib import Path

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.recorder.mcap_io import U64, PomonaWriter, configs_metadata
from services.runtime.bounds import header_fault
from services.runtime.bus import Bus
from services.runtime.bus_cli import add_bus_arguments, open_bus_from_args
from services.runtime.config import ConfigError, load_config, parse_set_options
from services.runtime.metrics import BAD_INPUT, FRAME_ID_JUMP
from services.runtime.paths import git_revision

FLUSH_EVERY_S = 1.0
MAX_QUEUED_BYTES = 512 * 1024 * 1024  # the writer fell this far behind: drop (counted) rather than swell
# ... or this many messages behind: a flood of small messages costs ~500 B of Python objects each, twice
# its bytes, so the byte bound alone let 100,000 invented 250 B frames grow the recorder by 55 MB. A
# frame-sized queue is ~340 messages. Also what a stop waits for (the writer drains the queue): 3.3 s
# for 2,000 small messages on a 2-core box at a load of about 15 (docs/deploy.md, the bounds).
MAX_QUEUED_MESSAGES = 2_000
# Distinct keys recorded at most (one MCAP channel and a few counters each). A real box has a few dozen;
# a publisher inventing keys (a bug, or anyone on a plain router) must not grow the recorder all season.
MAX_KEYS = 4096


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("key", nargs="?", default="pomona/**", help="zenoh key expression (default pomona/**)")
    p.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing recording (default: refuse)")
    add_bus_arguments(p)
    p.add_argument(
        "--max-bytes",
        type=int,
        default=0,
        help="start a new file after this many bytes (0: one file); parts are OUT_000.mcap, OUT_001.mcap, ...",
    )
    p.add_argument(
        "--max-seconds",
        type=float,
        default=0.0,
        help="start a new file after this many seconds (0: one file); parts as for --max-bytes",
    )
    p.add_argument(
        "--duration-s", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)"
    )
    p.add_argument(
        "--config-dir",
        type=Path,
        default=None,
        help="folder of <service>.toml configs the pipeline runs with (stored in the file; default: embedded)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        help="a config override the pipeline runs with (stored in the file), as for pomona up",
    )
    p.add_argument(
        "--foxglove", action="store_true", help="also write Foxglove image, annotation and 3D scene channels"
    )
    p.add_argument(
        "--ros2",
        type=Path,
        default=None,
        metavar="BAG",
        help="also write a rosbag2 folder BAG (MCAP storage, CDR) of what the ROS 2 bridge publishes "
        "(grasps, fruits, tf), as pomona export-ros2 does; complete once the recorder stops",
    )
    p.add_argument(
        "--summary-json",
        type=Path,
        default=None,
        help='write {"channels": {key: n}, "missed": n, "gaps": {lives kept, retired, refused}, ...}',
    )


def effective_configs(config_dir: Path | None, sets: list[str] | None = None) -> dict[str, str]:
    """JSON of every service's config: embedded defaults, then ``<config_dir>/<service>.toml``, then
    ``SERVICE.KEY=VALUE`` overrides (what the pipeline was started with)."""
    from services.runtime.graph import load_pipeline

    stages = {spec.name: spec for spec in load_pipeline().stages}  # the services the pipeline runs
    by_service: dict[str, list[str]] = {}
    for item in sets or []:
        service, _, rest = item.partition(".")
        if service not in stages or "=" not in rest:
            raise ConfigError(
                f"--set {item!r}: expected SERVICE.KEY=VALUE with SERVICE one of {list(stages)}"
            )
        by_service.setdefault(service, []).append(rest)
    out = {}
    for name, spec in stages.items():
        toml = config_dir / f"{name}.toml" if config_dir else None
        overrides = parse_set_options(by_service.get(name, []))
        out[name] = load_config(spec.config_class(), toml if toml and toml.is_file() else None, overrides)
    return configs_metadata(out)


def header_of(payload: bytes) -> m.Header | None:
    """The message's header (the codec's reader: no copy of a frame's arrays), or None: a payload we
    cannot read is still recorded, and counted."""
    try:
        return codec.decode_header(payload, m.Header)
    except DecodeError:
        return None


# FrameGaps' bounds (what a publisher inventing epochs or ids can cost the recorder, docs/deploy.md):
MAX_GAP_LIVES_PER_CAMERA = 16  # camera lives kept per camera (a real camera has one at a time)
MAX_GAP_LIVES = 1024  # camera lives kept in all; past either bound the least recently active is retired
MAX_GAP_JUMP = 100_000  # an id this far above its life's highest is refused (a camera's ids go up by 1)


class _Life:
    """The frame ids one camera life (robot/camera, epoch) recorded: span, count, and which of the last
    ``window`` ids came (a bitmap: ``window`` bits, whatever the ids)."""

    __slots__ = ("hi", "lo", "n", "recent")

    def __init__(self, frame_id: int, window: int) -> None:
        self.lo = self.hi = frame_id
        self.n = 0
        self.recent = bytearray((window + 7) // 8)

    def _bit(self, frame_id: int, window: int) -> tuple[int, int]:
        i = frame_id % window
        return i >> 3, 1 << (i & 7)

    def seen(self, frame_id: int, window: int) -> bool:
        byte, bit = self._bit(frame_id, window)
        return bool(self.recent[byte] & bit)

    def mark(self, frame_id: int, window: int) -> None:
        if frame_id > self.hi:  # the window moves up: forget the ids that fall out of it
            if frame_id - self.hi >= window:
                self.recent[:] = bytes(len(self.recent))
            else:
                for old in range(self.hi + 1, frame_id + 1):
                    byte, bit = self._bit(old, window)
                    self.recent[byte] &= ~bit & 0xFF
        byte, bit = self._bit(frame_id, window)
        self.recent[byte] |= bit


class FrameGaps:
    """Frame ids seen per camera life; ``missed`` counts the ids between a life's first and last that
    never came. Bounded for a season whatever arrives: per life a span, a count and a bitmap of the last
    ``window`` ids (to tell a repeat from a new frame; frames of one camera arrive about in order); at
    most :data:`MAX_GAP_LIVES_PER_CAMERA` lives per camera and :data:`MAX_GAP_LIVES` in all (a retired
    life's figures stay in its camera's totals); an id more than :data:`MAX_GAP_JUMP` above its life's
    highest is refused (``refused["frame_id_jump"]``), so ids 0 and 2**62 never report 4.6e18 missed."""

    def __init__(
        self,
        window: int = 4096,
        max_lives_per_camera: int = MAX_GAP_LIVES_PER_CAMERA,
        max_lives: int = MAX_GAP_LIVES,
        max_jump: int = MAX_GAP_JUMP,
    ) -> None:
        self.window = window
        self.max_lives_per_camera, self.max_lives, self.max_jump = max_lives_per_camera, max_lives, max_jump
        self.lives: OrderedDict[tuple[str, int], _Life] = OrderedDict()  # least recently active first
        self._per_camera: Counter = Counter()  # camera -> lives kept
        self.retired: dict[str, list[int]] = {}  # camera -> [missed, recorded, lives] of retired lives
        self.refused: Counter = Counter()  # reason -> frames not counted

    def _retire(self, key: tuple[str, int]) -> None:
        life = self.lives.pop(key)
        self._per_camera[key[0]] -= 1
        if not self._per_camera[key[0]]:
            del self._per_camera[key[0]]
        r = self.retired.setdefault(key[0], [0, 0, 0])
        r[0] += life.hi - life.lo + 1 - life.n
        r[1] += life.n
        r[2] += 1

    def _oldest(self, which) -> tuple[str, int]:
        """The least recently active life ``which`` takes, one with a single frame first (what a flood of
        invented epochs makes): a life that keeps sending frames is retired last."""
        first = None
        for i, (k, life) in enumerate(self.lives.items()):
            if which(k):
                if life.n <= 1:
                    return k
                first = first or k
            if i >= 64 and first is not None:  # a bounded look: each new life costs O(1)
                break
        return first

    def add(self, camera: str, frame_id: int, epoch: int = 0) -> None:
        key = (camera, epoch)
        life = self.lives.get(key)
        if life is None:
            if self._per_camera[camera] >= self.max_lives_per_camera:
                self._retire(self._oldest(lambda k: k[0] == camera))
            elif len(self.lives) >= self.max_lives:
                self._retire(self._oldest(lambda k: True))
            life = self.lives[key] = _Life(frame_id, self.window)
            self._per_camera[camera] += 1
        else:
            self.lives.move_to_end(key)
        if frame_id > life.hi + self.max_jump:
            self.refused[FRAME_ID_JUMP] += 1
            return
        if frame_id <= life.hi and (frame_id <= life.hi - self.window or life.seen(frame_id, self.window)):
            return  # a repeat (a replay's), or too late to tell: not a new frame
        life.mark(frame_id, self.window)
        life.lo, life.hi = min(life.lo, frame_id), max(life.hi, frame_id)
        life.n += 1

    def by_camera(self) -> dict[str, tuple[int, int, int]]:
        """camera -> (ids missed, frames recorded, camera lives), over its lives."""
        out: dict[str, list[int]] = {cam: list(v) for cam, v in self.retired.items()}
        for (cam, _), life in self.lives.items():
            o = out.setdefault(cam, [0, 0, 0])
            o[0] += life.hi - life.lo + 1 - life.n
            o[1] += life.n
            o[2] += 1
        return {cam: tuple(v) for cam, v in out.items()}

    def bounds(self) -> dict:
        """What the bounds did: lives kept (in all and per camera), retired, and frames refused by reason."""
        return {
            "lives_kept": len(self.lives),
            "lives_kept_by_camera": dict(self._per_camera),
            "lives_retired": sum(r[2] for r in self.retired.values()),
            "refused": dict(self.refused),
            "cameras": {
                cam: {"missed": v[0], "recorded": v[1], "lives": v[2]} for cam, v in self.by_camera().items()
            },
        }

    def missed_by_camera(self) -> dict[str, int]:
        return {cam: v[0] for cam, v in self.by_camera().items()}

    def missed(self) -> int:
        return sum(self.missed_by_camera().values())


class Recorder:
    """Subscribes to ``key_expr``; a writer thread stores each message into (split) MCAP files."""

    def __init__(
        self,
        bus: Bus,
        out: Path,
        key_expr: str = "pomona/**",
        max_bytes: int = 0,
        max_seconds: float = 0.0,
        metadata: dict[str, dict[str, str]] | None = None,
        foxglove: bool = False,
        ros2_bag: Path | None = None,
        force: bool = False,
    ) -> None:
        self.bus = bus
        self.force = force
        self.out = Path(out)
        self.key_expr = key_expr
        self.max_bytes = max_bytes
        self.max_seconds = max_seconds
        self.metadata = metadata or {}
        self.split = bool(max_bytes or max_seconds)
        self.files: list[Path] = []
        self.channels: Counter = Counter()
        self.undecodable: Counter = Counter()
        self.bad_stamps: Counter = Counter()  # a trail/capture stamp that is not a uint64: log time kept
        self.dropped_behind = 0
        self.not_written = 0  # messages that arrived after a write error
        self.beyond_max_keys = 0  # messages on a new key once MAX_KEYS keys were recorded
        self._keys: set[str] = set()
        # A write error (disk full, the file's disk gone) or any other failure of the writer stops it: set
        # with the error, so `pomona record` exits non-zero instead of looking healthy while it records
        # nothing; the file is finished up to the failure.
        self.failed = threading.Event()
        self.error: Exception | None = None
        self.gaps = FrameGaps()
        self._queue: queue.Queue = queue.Queue()
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._last_ns = 0
        self._writer: PomonaWriter | None = None
        self._file_started = 0.0
        self._foxglove = None
        if foxglove:
            from services.recorder.foxglove import FoxgloveDeriver

            self._foxglove = FoxgloveDeriver()
        self._ros2 = None
        if ros2_bag is not None:
            from services.recorder.export_ros2 import Ros2BagWriter

            self._ros2 = Ros2BagWriter(Path(ros2_bag))  # FileExistsError (an OSError) when it exists
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._handle = None

    def start(self) -> None:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._open_next()
        self._thread.start()
        self._handle = self.bus.subscribe(self.key_expr, self._on_sample)

    def _on_sample(self, key: str, payload: bytes) -> None:
        # Under the lock, so the queue is in log-time order (file order = log-time order).
        with self._lock:
            if self.failed.is_set():
                self.not_written += 1
                return
            if self._queued_bytes > MAX_QUEUED_BYTES or self._queue.qsize() >= MAX_QUEUED_MESSAGES:
                self.dropped_behind += 1
                return
            if key not in self._keys:
                if len(self._keys) >= MAX_KEYS:
                    self.beyond_max_keys += 1
                    return
                self._keys.add(key)
            now = max(time.time_ns(), self._last_ns)
            self._last_ns = now
            self._queued_bytes += len(payload)
            self._queue.put((key, payload, now))

    def _path(self, index: int) -> Path:
        if not self.split:
            return self.out
        return self.out.with_name(f"{self.out.stem}_{index:03d}{self.out.suffix or '.mcap'}")

    def _open_next(self) -> None:
        if self._writer is not None:
            self._writer.finish()
        path = self._path(len(self.files))
        meta = dict(self.metadata)
        meta["pomona"] = {**meta.get("pomona", {}), "part": str(len(self.files)), "key_expr": self.key_expr}
        self._writer = PomonaWriter(path, meta, force=self.force)
        if self._foxglove is not None:
            self._foxglove.bind(self._writer)
        self.files.append(path)
        self._file_started = time.monotonic()

    def _write_loop(self) -> None:
        try:
            self._write_until_stopped()
        except Exception as exc:  # any failure: said and counted, never a writer thread dying silently
            self.error = exc
            self.failed.set()
            with self._lock:  # what is still queued is not written: counted
                while True:
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if item is not None:
                        self.not_written += 1
                        self._queued_bytes -= len(item[1])

    def _write_until_stopped(self) -> None:
        last_flush, unflushed = time.monotonic(), 0
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_EVERY_S / 2)
            except queue.Empty:
                item = ...
            if item is None:
                return
            if item is not ...:
                key, payload, log_ns = item
                with self._lock:
                    self._queued_bytes -= len(payload)
                try:
                    self._write(key, payload, log_ns)
                except Exception:
                    self.not_written += 1
                    raise
                unflushed += 1
            if unflushed and (item is ... or time.monotonic() - last_flush >= FLUSH_EVERY_S):
                # On disk within about a second: a recorder killed outright (power, SIGKILL) loses at most that.
                self._writer.flush()  # and fsync
                last_flush, unflushed = time.monotonic(), 0

    def _write(self, key: str, payload: bytes, log_ns: int) -> None:
        if (
            self.split
            and self._writer.messages
            and (
                (self.max_bytes and self._writer.bytes_written + len(payload) > self.max_bytes)
                or (self.max_seconds and time.monotonic() - self._file_started >= self.max_seconds)
            )
        ):
            self._open_next()
        header = header_of(payload)
        topic = keys.topic_for_key(key)
        publish_ns, sequence = log_ns, 0
        if header is None:
            self.undecodable[key] += 1
        else:
            publish_ns = header.trail[-1].pub_ns if header.trail else header.stamp_ns
            if not 0 <= publish_ns <= U64:  # a StageStamp with pub_ns -1 decodes: stored, counted
                self.bad_stamps[key] += 1
                publish_ns = log_ns
            sequence = header.frame_id
            if topic is keys.FRAME:
                if header_fault(header, key) is None:  # the key's own names: as many cameras as keys
                    self.gaps.add(f"{header.robot}/{header.camera}", header.frame_id, header.epoch)
                else:
                    self.gaps.refused[BAD_INPUT] += 1
        self._writer.add(key, payload, log_ns, publish_ns, sequence)
        self.channels[key] += 1
        if self._foxglove is not None and topic is not None:
            self._foxglove.feed(topic, payload, log_ns)
        if self._ros2 is not None:
            self._ros2.feed(key, payload, log_ns)

    def stop(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
        self._queue.put(None)
        self._thread.join()
        if self._ros2 is not None:
            self._ros2.close()
        if self._writer is not None and self.failed.is_set():
            self._writer.abort()  # a valid file up to the failure where the disk allows
        elif self._writer is not None:
            try:
                self._writer.finish()
            except OSError as exc:
                self.error = exc
                self.failed.set()

    def summary(self) -> dict:
        out = {"channels": dict(sorted(self.channels.items())), "missed": self.gaps.missed()}
        out["gaps"] = self.gaps.bounds()
        out["dropped_behind"], out["beyond_max_keys"] = self.dropped_behind, self.beyond_max_keys
        if self.bad_stamps:
            out["bad_stamps"] = sum(self.bad_stamps.values())
        if self.error is not None:
            out["not_written"] = self.not_written
        return out

    def report(self) -> str:
        lines = [f"recorded {sum(self.channels.values())} message(s) into {', '.join(map(str, self.files))}"]
        for key, n in sorted(self.channels.items()):
            lines.append(f"  {key}: {n}")
        by_cam = self.gaps.by_camera()
        if by_cam:
            for cam, (missed, n, lives) in sorted(by_cam.items()):
                lines.append(f"missed frames {cam}: {missed} ({n} recorded, {lives} camera life(s))")
        else:
            lines.append("missed frames: 0 (no frames recorded)")
        if self._foxglove is not None:
            lines.append(
                f"Foxglove messages derived: {self._foxglove.written} ({self._foxglove.bad} undecodable)"
            )
        if self._ros2 is not None:
            c = self._ros2.counts()
            per_topic = ", ".join(f"{t} {n}" for t, n in sorted(c["written"].items())) or "nothing"
            lines.append(f"ROS 2 bag {self._ros2.out}: {per_topic}")
        if self.dropped_behind:
            lines.append(f"dropped by the recorder (writer behind): {self.dropped_behind}")
        if self.error is not None:
            lines.append(f"NOT written after a write error ({self.error}): {self.not_written}")
        retired = self.gaps.bounds()["lives_retired"]
        if retired:
            lines.append(
                f"camera lives retired from the missed count's store (at most {self.gaps.max_lives_per_camera} "
                f"per camera, {self.gaps.max_lives} in all; their figures kept): {retired}"
            )
        for reason, n in sorted(self.gaps.refused.items()):
            lines.append(f"frames left out of the missed count ({reason}): {n}")
        if self.beyond_max_keys:
            lines.append(f"not recorded, on keys beyond the first {MAX_KEYS}: {self.beyond_max_keys}")
        for key, n in sorted(self.bad_stamps.items()):
            lines.append(f"  a stamp that is not a uint64 (stored with the log time): {key}: {n}")
        for key, n in sorted(self.undecodable.items()):
            lines.append(f"  without a readable header (stored as is): {key}: {n}")
        return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    try:
        configs = effective_configs(args.config_dir, args.set)
    except ConfigError as exc:
        print(f"pomona record: {exc}", file=sys.stderr)
        return 2
    metadata = {
        "pomona": {
            "git_revision": git_revision(),
            "started_ns": str(time.time_ns()),
            "argv": " ".join(sys.argv),
        },
        "configs": configs,
    }
    bus = open_bus_from_args(args, "pomona record")
    if bus is None:
        return 2
    try:
        rec = Recorder(
            bus,
            args.out,
            args.key,
            args.max_bytes,
            args.max_seconds,
            metadata,
            args.foxglove,
            args.ros2,
            force=args.force,
        )
        rec.start()
    except OSError as exc:
        hint = " (--force overwrites it)" if isinstance(exc, FileExistsError) else ""
        print(f"pomona record: {exc.filename or args.out}: {exc.strerror or exc}{hint}", file=sys.stderr)
        bus.close()
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"recording {args.key} into {args.out}; Ctrl-C stops", flush=True)
    deadline = time.monotonic() + args.duration_s if args.duration_s else None
    try:
        while not stop.is_set() and not rec.failed.is_set():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            stop.wait(0.2 if left is None else min(0.2, left))
    finally:
        rec.stop()
        bus.close()
    print(rec.report(), flush=True)
    if args.summary_json:
        args.summary_json.write_text(json.dumps(rec.summary(), indent=2))
    if rec.error is not None:
        err = rec.error
        where = getattr(err, "filename", None) or rec.files[-1]
        what = getattr(err, "strerror", None) or f"{type(err).__name__}: {err}"
        print(f"pomona record: writing {where}: {what}", file=sys.stderr)
        return 1
    return 0
