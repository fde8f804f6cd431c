"""``python -m services.offline.bench.trail_tap --connect EP --out F.jsonl``: the timing trail of every
Detections message, one JSON line each, until SIGTERM (``pomona bench boxes`` runs it on the sensor box).

From the trail the bench reads the frame's hop from the camera to recognition (camera ``pub_ns`` to
recognition ``recv_ns``: the bus, the routers and the link) and recognition's own time (``recv_ns`` to
``pub_ns``: decompressing a frame that crossed a link, and the model), so a link's cost is seen apart
from the load on the boxes' cores. Every stamp is the host's one wall clock (the rig's boxes share it).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from proto import codec
from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m


def hop_figures(path: Path, skip: int = 5) -> dict:
    """p50/p99 (s) of the camera -> recognition hop and of recognition's time, leaving out the first
    ``skip`` frames (warm-up), from a trail tap's lines."""
    hops, recog = [], []
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # the last line of a tap stopped mid-write
            continue
    for row in sorted(rows, key=lambda x: x["frame_id"])[skip:]:
        t = {s["stage"]: s for s in row["trail"]}
        if "camera_ingest" in t and "recognition" in t:
            hops.append((t["recognition"]["recv_ns"] - t["camera_ingest"]["pub_ns"]) / 1e9)
            recog.append((t["recognition"]["pub_ns"] - t["recognition"]["recv_ns"]) / 1e9)

    def pct(xs: list[float]) -> dict | None:
        if not xs:
            return None
        return {"p50": round(float(np.percentile(xs, 50)), 4), "p99": round(float(np.percentile(xs, 99)), 4)}

    return {"frames": len(hops), "camera_to_recognition_s": pct(hops), "recognition_s": pct(recog)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trail_tap", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", required=True, help="the router to connect to (a zenoh endpoint)")
    p.add_argument("--out", type=Path, required=True, help="JSON lines: frame_id, camera, trail")
    args = p.parse_args(argv)
    from services.runtime.bus import ZenohBus
    from services.runtime.config import BusConfig

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    bus = ZenohBus(BusConfig(connect=[args.connect], open_timeout_s=120.0))
    lock = threading.Lock()
    with open(args.out, "a") as out:

        def got(_key: str, payload: bytes) -> None:
            try:
                h = codec.decode(payload, m.Detections).header
            except DecodeError:
                return
            trail = [{"stage": s.stage, "recv_ns": s.recv_ns, "pub_ns": s.pub_ns} for s in h.trail]
            with lock:
                out.write(json.dumps({"frame_id": h.frame_id, "camera": h.camera, "trail": trail}) + "\n")
                out.flush()

        handle = bus.subscribe(keys.DETECTIONS.any_key(), got)
        print("tapping", flush=True)
        stop.wait()
        handle.close()
    bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
