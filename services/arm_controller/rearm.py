"""``pomona arm rearm``: the operator's explicit re-arm of an arm stopped by its deadman.

Sends one ArmHeartbeat with ``rearm`` true on the arm's heartbeat key (repeated for ``--repeat-s`` so a
controller that is just reconnecting still gets it). The arm controller logs "re-armed by ...".
"""

from __future__ import annotations

import argparse
import socket
import time

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect", default="tcp/127.0.0.1:7447", help="router endpoint (default tcp/127.0.0.1:7447)"
    )
    p.add_argument("--robot", default="harvester1", help="robot name (default harvester1)")
    p.add_argument("--camera", default="cam0", help="camera name in the key (default cam0)")
    p.add_argument("--repeat-s", type=float, default=1.0, help="send for this long, 5 per second (default 1)")


def run(args: argparse.Namespace) -> int:
    try:
        bus = open_bus(BusConfig(mode="client", connect=[args.connect], open_timeout_s=5.0))
    except ConnectionError as exc:
        print(f"pomona arm rearm: {exc}")
        return 2
    sender = f"operator-{socket.gethostname().split('.')[0]}"
    try:
        deadline, seq = time.monotonic() + args.repeat_s, 0
        while True:
            seq += 1
            hb = m.ArmHeartbeat(
                header=m.make_header(m.ArmHeartbeat.SCHEMA, args.robot, args.camera, seq, time.time_ns()),
                sender=sender,
                seq=seq,
                rearm=True,
            )
            bus.put(keys.ARM_HEARTBEAT, keys.ARM_HEARTBEAT.key(args.robot, args.camera), codec.encode(hb))
            if time.monotonic() >= deadline:
                break
            time.sleep(0.2)
    finally:
        bus.close()
    print(f"re-arm sent ({seq} heartbeat(s) with rearm=true as {sender})")
    return 0
