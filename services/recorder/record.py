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
from collections import Counter, defaultdict
from pathlib import Path

import msgpack

from proto.v1 import keys
from services.recorder.mcap_io import PomonaWriter, configs_metadata
from services.runtime.bus import Bus
from services.runtime.bus_cli import add_bus_arguments, open_bus_from_args
from services.runtime.config import ConfigError, load_config, parse_set_options
from services.runtime.paths import git_revision

FLUSH_EVERY_S = 1.0
MAX_QUEUED_BYTES = 512 * 1024 * 1024  # the writer fell this far behind: drop (counted) rather than swell


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("key", nargs="?", default="pomona/**", help="zenoh key expression (default pomona/**)")
    p.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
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
        "--summary-json", type=Path, default=None, help='write {"channels": {key: n}, "missed": n}'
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


def header_of(payload: bytes) -> dict | None:
    """The header map of a msgpack message, or None (a payload we cannot read is still recorded)."""
    try:
        raw = msgpack.unpackb(payload, raw=False, max_ext_len=0)
    except Exception:
        return None
    header = raw.get("header") if isinstance(raw, dict) else None
    return header if isinstance(header, dict) else None


class FrameGaps:
    """Frame ids seen per camera; ``missed`` counts the ids between the first and last that never came."""

    def __init__(self) -> None:
        self.seen: dict[str, set[int]] = defaultdict(set)

    def add(self, camera: str, frame_id: int) -> None:
        self.seen[camera].add(frame_id)

    def missed_by_camera(self) -> dict[str, int]:
        return {cam: max(ids) - min(ids) + 1 - len(ids) for cam, ids in self.seen.items() if ids}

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
    ) -> None:
        self.bus = bus
        self.out = Path(out)
        self.key_expr = key_expr
        self.max_bytes = max_bytes
        self.max_seconds = max_seconds
        self.metadata = metadata or {}
        self.split = bool(max_bytes or max_seconds)
        self.files: list[Path] = []
        self.channels: Counter = Counter()
        self.undecodable: Counter = Counter()
        self.dropped_behind = 0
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
            if self._queued_bytes > MAX_QUEUED_BYTES:
                self.dropped_behind += 1
                return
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
        self._writer = PomonaWriter(path, meta)
        if self._foxglove is not None:
            self._foxglove.bind(self._writer)
        self.files.append(path)
        self._file_started = time.monotonic()

    def _write_loop(self) -> None:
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
                self._write(key, payload, log_ns)
                unflushed += 1
            if unflushed and (item is ... or time.monotonic() - last_flush >= FLUSH_EVERY_S):
                # On disk within about a second: a recorder killed outright (power, SIGKILL) loses at most that.
                self._writer.writer.flush()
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
            trail = header.get("trail") or []
            stamps = [s.get("pub_ns") for s in trail if isinstance(s, dict)]
            stamp = stamps[-1] if stamps and isinstance(stamps[-1], int) else header.get("stamp_ns")
            publish_ns = stamp if isinstance(stamp, int) and stamp >= 0 else log_ns
            fid = header.get("frame_id")
            sequence = fid if isinstance(fid, int) and fid >= 0 else 0
            if topic is keys.FRAME and isinstance(fid, int):
                self.gaps.add(f"{header.get('robot')}/{header.get('camera')}", fid)
        self._writer.add(key, payload, log_ns, publish_ns, sequence)
        self.channels[key] += 1
        if self._foxglove is not None and topic is not None:
            self._foxglove.feed(topic, payload, log_ns)

    def stop(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
        self._queue.put(None)
        self._thread.join()
        if self._writer is not None:
            self._writer.finish()

    def summary(self) -> dict:
        return {"channels": dict(sorted(self.channels.items())), "missed": self.gaps.missed()}

    def report(self) -> str:
        lines = [f"recorded {sum(self.channels.values())} message(s) into {', '.join(map(str, self.files))}"]
        for key, n in sorted(self.channels.items()):
            lines.append(f"  {key}: {n}")
        by_cam = self.gaps.missed_by_camera()
        if by_cam:
            for cam, n in sorted(by_cam.items()):
                ids = self.gaps.seen[cam]
                lines.append(f"missed frames {cam}: {n} (ids {min(ids)}..{max(ids)}, {len(ids)} recorded)")
        else:
            lines.append("missed frames: 0 (no frames recorded)")
        if self._foxglove is not None:
            lines.append(
                f"Foxglove messages derived: {self._foxglove.written} ({self._foxglove.bad} undecodable)"
            )
        if self.dropped_behind:
            lines.append(f"dropped by the recorder (writer behind): {self.dropped_behind}")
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
        rec = Recorder(bus, args.out, args.key, args.max_bytes, args.max_seconds, metadata, args.foxglove)
        rec.start()
    except OSError as exc:
        print(f"pomona record: {args.out}: {exc.strerror or exc}", file=sys.stderr)
        bus.close()
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"recording {args.key} into {args.out}; Ctrl-C stops", flush=True)
    try:
        stop.wait(args.duration_s or None)
    finally:
        rec.stop()
        bus.close()
    print(rec.report(), flush=True)
    if args.summary_json:
        args.summary_json.write_text(json.dumps(rec.summary(), indent=2))
    return 0
