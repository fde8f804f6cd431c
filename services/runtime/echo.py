"""Subscribe to a key expression and print each decoded message: header, sizes, a short summary."""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from services.runtime.bus_cli import add_bus_arguments, open_bus_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("key", nargs="?", default="pomona/**", help="zenoh key expression (default pomona/**)")
    add_bus_arguments(p)
    p.add_argument("--count", type=int, default=0, help="exit after this many messages (0: run until Ctrl-C)")
    p.add_argument("--timeout-s", type=float, default=0.0, help="exit after this many seconds (0: never)")


def summarize(message: object) -> str:
    """One line per message: the interesting sizes and values, no arrays dumped."""
    parts = []
    for name, value in vars(message).items():
        if name == "header":
            continue
        if isinstance(value, np.ndarray):
            parts.append(f"{name}={value.dtype}{list(value.shape)}")
        elif isinstance(value, list):
            parts.append(f"{name}=[{len(value)}]")
        elif hasattr(value, "__dataclass_fields__"):
            parts.append(f"{name}=<{type(value).__name__}>")
        else:
            parts.append(f"{name}={value!r}")
    return " ".join(parts)


def format_sample(key: str, payload: bytes) -> str:
    topic = keys.topic_for_key(key)
    if topic is None:
        return f"{key}: {len(payload)} bytes (not a Pomona v1 topic)"
    try:
        msg = codec.decode(payload, topic.message)
    except DecodeError as exc:
        return f"{key}: {len(payload)} bytes, UNDECODABLE {topic.message.__name__} ({exc})"
    h = msg.header
    age_ms = (time.time_ns() - h.stamp_ns) / 1e6
    stages = ",".join(s.stage for s in h.trail)
    return (
        f"{key}: {topic.message.__name__} frame_id={h.frame_id} robot={h.robot} camera={h.camera} "
        f"age={age_ms:.1f}ms trail=[{stages}] {len(payload)}B | {summarize(msg)}"
    )


def run(args: argparse.Namespace) -> int:
    bus = open_bus_from_args(args, "pomona echo")
    if bus is None:
        return 2
    seen = 0
    done = threading.Event()
    lock = threading.Lock()

    def on_sample(key: str, payload: bytes) -> None:
        nonlocal seen
        with lock:
            if done.is_set():
                return
            print(format_sample(key, payload), flush=True)
            seen += 1
            if args.count and seen >= args.count:
                done.set()

    handle = bus.subscribe(args.key, on_sample)
    try:
        done.wait(args.timeout_s or None)
    except KeyboardInterrupt:
        pass
    finally:
        handle.close()
        bus.close()
    print(f"{seen} message(s)", file=sys.stderr)
    return 0
