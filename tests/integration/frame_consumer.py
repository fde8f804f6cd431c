"""A separate process for the bus integration test: a slow latest-value consumer of Frames.

Prints one line per processed frame: ``<frame_id> <sha256 of colour+depth>``, and at the end
``STALE <n>`` (frames replaced in the one-place mailbox before they were taken).
"""

from __future__ import annotations

import hashlib
import sys
import threading
import time

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from services.runtime.service import LatestSlot


def main(endpoint: str, work_s: float) -> None:
    bus = open_bus(BusConfig(mode="client", connect=[endpoint]))
    slot = LatestSlot()
    stale = 0
    lock = threading.Lock()

    def on_frame(key: str, payload: bytes) -> None:
        nonlocal stale
        if slot.offer(codec.decode(payload, m.Frame)) is not None:
            with lock:
                stale += 1

    bus.subscribe(keys.FRAME.key("it", "cam0"), on_frame)
    print("READY", flush=True)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    while not stop.is_set():
        frame = slot.take(0.05)
        if frame is None:
            continue
        digest = hashlib.sha256(frame.color.tobytes() + frame.depth.tobytes()).hexdigest()
        print(f"{frame.header.frame_id} {digest}", flush=True)
        time.sleep(work_s)  # the slow consumer
    print(f"STALE {stale}", flush=True)
    bus.close()


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
