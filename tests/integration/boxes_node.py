"""A Zenoh node for the network-box tests, run inside a box's namespace (``python -m
tests.integration.boxes_node MODE CONFIG [ARG]``):

- ``router CONFIG``: a router on that JSON5 config;
- ``token CONFIG KEY``: a session that declares the liveliness token KEY; prints ``open`` once it is
  declared, or ``refused: <error>`` when the session cannot be opened (exit 3);
- ``watch CONFIG PATTERN``: a session that prints ``+KEY`` / ``-KEY`` for every liveliness change;
- ``frames-in ENDPOINT``: a client of the router at ENDPOINT that prints ``frame ID BYTES LATENCY_S``
  for each Frame it receives (latency from the camera's publish stamp: both boxes share one clock);
- ``frames-out ENDPOINT N HZ``: a client that publishes N 640x480 RGB-D Frames (noise: incompressible)
  at HZ through :class:`ZenohBus` as a camera does (shared memory above its threshold), then exits.

Each runs until SIGTERM."""

from __future__ import annotations

import signal
import sys
import threading


def main(argv: list[str]) -> int:
    import zenoh

    from services.runtime.bus import ZenohBus
    from services.runtime.config import BusConfig
    from services.runtime.router import open_router

    mode, config = argv[0], argv[1]
    if mode.startswith("frames-"):
        return frames(mode, config, argv[2:])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if mode == "router":
        session = open_router([], config_file=config)
        print("router up", flush=True)
        stop.wait()
        session.close()
        return 0
    try:
        bus = ZenohBus(BusConfig(config_file=config, open_timeout_s=3.0))
    except (zenoh.ZError, RuntimeError, OSError) as exc:
        print(f"refused: {exc}", flush=True)
        return 3
    handles = []
    if mode == "token":
        handles.append(bus.declare_token(argv[2]))
        print("open", flush=True)
    else:
        handles.append(
            bus.watch_liveliness(argv[2], lambda key, alive: print(("+" if alive else "-") + key, flush=True))
        )
        print("watching", flush=True)
    stop.wait()
    for h in handles:
        h.close()
    bus.close()
    return 0


def frames(mode: str, endpoint: str, rest: list[str]) -> int:
    import time

    import numpy as np

    from proto import codec
    from proto.v1 import keys
    from proto.v1 import messages as m
    from services.runtime.bus import ZenohBus
    from services.runtime.config import BusConfig

    bus = ZenohBus(BusConfig(connect=[endpoint]))
    key = keys.FRAME.key("harvester1", "cam0")
    if mode == "frames-in":
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())

        def got(_key: str, payload: bytes) -> None:
            f = codec.decode(payload, m.Frame)
            latency_s = (time.time_ns() - f.header.trail[-1].pub_ns) / 1e9
            print(f"frame {f.header.frame_id} {len(payload)} {latency_s:.4f}", flush=True)

        handle = bus.subscribe(key, got)
        print("subscribed", flush=True)
        stop.wait()
        handle.close()
        bus.close()
        return 0
    n, hz = int(rest[0]), float(rest[1])
    rng = np.random.default_rng(0)
    intr = m.CameraIntrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)
    for k in range(n):
        time.sleep(1.0 / hz)
        stamp = m.StageStamp(stage="camera_ingest", instance="link-test", recv_ns=time.time_ns(), pub_ns=0)
        header = m.make_header(m.Frame.SCHEMA, "harvester1", "cam0", k, time.time_ns(), [stamp])
        color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        depth = rng.integers(300, 3000, (480, 640), dtype=np.uint16)
        stamp.pub_ns = time.time_ns()
        frame = m.Frame(header=header, color=color, depth=depth, intrinsics=intr)
        bus.put(keys.FRAME, key, codec.encode(frame))
    print(f"sent {n} shm_puts {bus.shm_puts}", flush=True)
    time.sleep(2.0)  # the last frame leaves before the session closes
    bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
