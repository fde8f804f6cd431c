"""Publish a recording back onto the bus in log-time order, at recorded pace or as fast as the bus takes.

Every message goes out reliable, with blocking congestion control and one priority, so ``--speed 0``
delivers each message in order instead of dropping under a burst (frames are best-effort live).

A replay never moves an arm: arm commands and heartbeats (the deadman's and the operator's re-arm,
:data:`ARM_TOPICS`) are left out unless ``--include-arm``, and even then every arm controller refuses the
commands (older than its ``max_command_age_s``: ``stale``; already seen: ``duplicate``).

``--loop`` sends the recording again and again. The first pass is the recording's bytes; every later pass
gives each camera life of the file a fresh epoch (``Header.epoch``; frames and what answers them keep
belonging together), so every frame ledger counts a second pass as new frames instead of duplicates.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.recorder.mcap_io import RecordingDamagedError, RecordingError, check_file, read_messages
from services.runtime.bus import Bus, canonical_key_expr, key_matches
from services.runtime.bus_cli import add_bus_arguments, open_bus_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="the MCAP recording")
    p.add_argument(
        "--speed", type=float, default=1.0, help="1: recorded pace, 2: twice as fast, 0: as fast as possible"
    )
    p.add_argument(
        "--topics",
        nargs="+",
        default=None,
        metavar="KEYEXPR",
        help="only these keys / key expressions (default: all), e.g. 'pomona/*/*/frame/**'",
    )
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument(
        "--include-arm",
        action="store_true",
        help="also replay arm commands and heartbeats / re-arms (left out by default; "
        "arm controllers refuse replayed commands as stale anyway)",
    )
    add_bus_arguments(p)
    p.add_argument(
        "--summary-json",
        type=Path,
        default=None,
        help='write {"sent": n, "skipped": n, "passes": n, "arm_left_out": n}',
    )


# What could move or re-arm an arm: never replayed unless asked for.
ARM_TOPICS = (keys.ARM_COMMAND, keys.ARM_HEARTBEAT)


def replay_topic(key: str) -> keys.Topic | None:
    topic = keys.topic_for_key(key)
    if topic is None:
        return None
    return keys.Topic(topic.name, topic.message, keys.Delivery.RELIABLE, "DATA")


class Replayer:
    def __init__(
        self,
        bus: Bus,
        path: Path,
        speed: float = 1.0,
        topics: list[str] | None = None,
        include_arm: bool = False,
    ) -> None:
        self.bus, self.path, self.speed, self.topics = bus, Path(path), speed, topics
        self.include_arm = include_arm
        self.arm_left_out = 0  # arm commands and heartbeats not replayed (no --include-arm)
        self.sent = 0
        self.skipped = 0  # not a Pomona topic (no QoS to publish it with)
        self.filtered = 0  # left out by --topics
        self.passes = 0  # passes started (--loop)
        self.unrenamed = 0  # later passes' messages sent as recorded: no readable header to renumber
        self.stop_event = threading.Event()
        self._wanted_keys: dict[str, bool] = {}
        self._epochs: dict[int, int] = {}  # this pass: recorded epoch -> the epoch it goes out with

    def _renamed(self, topic: keys.Topic, payload: bytes) -> bytes:
        """``payload`` with this pass's epoch for its recorded one (the recording's bytes on pass 1)."""
        if self.passes <= 1:
            return payload
        try:
            msg = codec.decode(payload, topic.message)
        except DecodeError:
            self.unrenamed += 1
            return payload
        header = getattr(msg, "header", None)
        if not isinstance(header, m.Header):
            self.unrenamed += 1
            return payload
        if header.epoch not in self._epochs:
            # Distinct per pass and per recorded life, and later than any live epoch (ns at this pass).
            self._epochs[header.epoch] = m.new_epoch() + len(self._epochs)
        header.epoch = self._epochs[header.epoch]
        return codec.encode(msg)

    def run_once(self) -> None:
        self.passes += 1
        self._epochs = {}
        t0_wall, t0_log = None, None
        for msg in read_messages(self.path):
            if self.stop_event.is_set():
                return
            if not self._wanted(msg.key):
                self.filtered += 1
                continue
            topic = replay_topic(msg.key)
            if topic is None:
                self.skipped += 1
                continue
            if not self.include_arm and keys.topic_for_key(msg.key) in ARM_TOPICS:
                self.arm_left_out += 1
                continue
            if self.speed > 0:
                if t0_wall is None:
                    t0_wall, t0_log = time.monotonic(), msg.log_ns
                due = t0_wall + (msg.log_ns - t0_log) / 1e9 / self.speed
                delay = due - time.monotonic()
                if delay > 0 and self.stop_event.wait(delay):
                    return
            self.bus.put(topic, msg.key, self._renamed(topic, msg.payload))
            self.sent += 1

    def _wanted(self, key: str) -> bool:
        if self.topics is None:
            return True
        if key not in self._wanted_keys:
            self._wanted_keys[key] = any(t == key or key_matches(t, key) for t in self.topics)
        return self._wanted_keys[key]


def run(args: argparse.Namespace) -> int:
    if args.speed < 0:
        print("pomona replay: --speed must be >= 0", file=sys.stderr)
        return 2
    try:
        check_file(args.file)
    except RecordingError as exc:
        print(f"pomona replay: {exc}", file=sys.stderr)
        return 2
    try:  # Zenoh's own rule decides what --topics means: an expression it refuses is an error, not "none"
        args.topics = None if args.topics is None else [canonical_key_expr(t) for t in args.topics]
    except ValueError as exc:
        print(f"pomona replay: --topics: {exc}", file=sys.stderr)
        return 2
    bus = open_bus_from_args(args, "pomona replay")
    if bus is None:
        return 2
    rep = Replayer(bus, args.file, args.speed, args.topics, include_arm=args.include_arm)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: rep.stop_event.set())
    code = 0
    try:
        while True:
            rep.run_once()
            if not args.loop or rep.stop_event.is_set():
                break
    except RecordingDamagedError as exc:
        print(f"pomona replay: {exc}", file=sys.stderr)
        code = 1
    except RecordingError as exc:
        print(f"pomona replay: {exc}", file=sys.stderr)
        code = 2
    finally:
        time.sleep(0.2)  # let the last reliable messages leave before the session closes
        bus.close()
    print(
        f"sent {rep.sent} in {rep.passes} pass(es), skipped {rep.skipped + rep.filtered + rep.arm_left_out} "
        f"({rep.filtered} left out by --topics, {rep.arm_left_out} arm commands/heartbeats without "
        "--include-arm)"
        + (f"; {rep.unrenamed} without a readable header sent as recorded" if rep.unrenamed else "")
    )
    if args.summary_json:
        summary = {
            "sent": rep.sent,
            "skipped": rep.skipped + rep.filtered + rep.arm_left_out,
            "passes": rep.passes,
            "arm_left_out": rep.arm_left_out,
        }
        args.summary_json.write_text(json.dumps(summary))
    return code
