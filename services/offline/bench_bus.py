"""Benchmark: one-way hop latency and throughput of a 640x480 RGB-D Frame between two processes.

The publisher (this process) and the subscriber (a child process) talk over real Zenoh sessions on
127.0.0.1, either directly (``peer``: the subscriber listens, the publisher connects) or through a Zenoh
router in a third process (``router``: the deployed topology). Hop latency = subscriber's decode finished
minus the publisher's time just before encoding, so it includes encode, transport and strict decode.
Both clocks are the same host's ``time.time_ns``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m

KEY = keys.FRAME.key("bench", "cam0")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("bench-bus.json"), help="JSON results file")
    p.add_argument("--frames", type=int, default=300, help="frames for the latency run (default 300)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="send rate of the latency run (default 30)")
    p.add_argument("--throughput-s", type=float, default=3.0, help="seconds of the flat-out run (default 3)")
    p.add_argument("--topology", choices=["router", "peer", "both"], default="both")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_frame(frame_id: int, rng: np.random.Generator) -> m.Frame:
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, "bench", "cam0", frame_id, time.time_ns()),
        color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
        depth=rng.integers(300, 1500, (480, 640), dtype=np.uint16),
        depth_scale_m=0.001,
        intrinsics=m.CameraIntrinsics(fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=640, height=480),
    )


def _subscriber_main(endpoint_args: list[str]) -> None:
    """Child: decode every frame, print one JSON line per frame: frame_id, send_ns, recv_ns."""
    from services.runtime.bus import open_bus
    from services.runtime.config import BusConfig

    mode, role, endpoint = endpoint_args
    cfg = BusConfig(
        mode=mode,
        connect=[endpoint] if role == "connect" else [],
        listen=[endpoint] if role == "listen" else [],
    )
    bus = open_bus(cfg)
    out = sys.stdout

    def on_frame(key: str, payload: bytes) -> None:
        arrived = time.time_ns()
        msg = codec.decode(payload, m.Frame)
        recv = time.time_ns()
        out.write(f"{msg.header.frame_id} {msg.header.stamp_ns} {recv} {recv - arrived}\n")
        out.flush()

    bus.subscribe(KEY, on_frame)
    print("READY", flush=True)
    sys.stdin.read()  # parent closes stdin to stop us
    bus.close()


def _run_topology(topology: str, args: argparse.Namespace) -> dict:
    from services.runtime.bus import open_bus
    from services.runtime.config import BusConfig

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = None
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if topology == "router":
        router = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "--log-level", "WARNING", "router", "--listen", endpoint],
            env=env,
        )
        time.sleep(1.0)
        sub_args, pub_cfg = ["client", "connect", endpoint], BusConfig(mode="client", connect=[endpoint])
    else:
        sub_args, pub_cfg = ["peer", "listen", endpoint], BusConfig(mode="peer", connect=[endpoint])
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from services.offline.bench_bus import _subscriber_main as s; s(sys.argv[1:])",
            *sub_args,
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert child.stdout is not None and child.stdin is not None
    assert child.stdout.readline().strip() == "READY"
    bus = open_bus(pub_cfg)
    rng = np.random.default_rng(0)
    frame = make_frame(0, rng)
    time.sleep(1.0)  # let the sessions meet and the subscription propagate
    try:
        # Latency: a steady rate, well under saturation.
        period = 1.0 / args.rate_hz
        n_lat = args.frames
        t_next = time.perf_counter()
        encode_ns = []
        for i in range(n_lat):
            frame.header.frame_id = i
            frame.header.stamp_ns = time.time_ns()
            payload = codec.encode(frame)
            encode_ns.append(time.time_ns() - frame.header.stamp_ns)
            bus.put(keys.FRAME, KEY, payload)
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
        time.sleep(0.5)
        # Throughput: flat out, frames topic QoS (congestion drops).
        t0 = time.perf_counter()
        sent = 0
        while time.perf_counter() - t0 < args.throughput_s:
            frame.header.frame_id = n_lat + sent
            frame.header.stamp_ns = time.time_ns()
            bus.put(keys.FRAME, KEY, codec.encode(frame))
            sent += 1
        send_s = time.perf_counter() - t0
        time.sleep(1.0)
    finally:
        bus.close()
        child.stdin.close()
        lines = child.stdout.read().split("\n")
        child.wait(10)
        if router is not None:
            router.terminate()
            router.wait(10)
    rows = np.array([[int(x) for x in ln.split()] for ln in lines if ln.strip()], dtype=np.int64).reshape(
        -1, 4
    )
    lat = rows[rows[:, 0] < n_lat]
    thr = rows[rows[:, 0] >= n_lat]
    hop_ms = (lat[:, 2] - lat[:, 1]) / 1e6
    recv_span_s = (thr[-1, 2] - thr[0, 2]) / 1e9 if len(thr) > 1 else float("nan")
    return {
        "topology": topology,
        "frame_bytes": len(codec.encode(frame)),
        "latency_frames_sent": n_lat,
        "latency_frames_received": len(lat),
        "hop_p50_ms": float(np.percentile(hop_ms, 50)),
        "hop_p90_ms": float(np.percentile(hop_ms, 90)),
        "hop_p99_ms": float(np.percentile(hop_ms, 99)),
        # Where a hop's time goes: our encode (validate + pack) and strict decode, the rest is Zenoh.
        "encode_p50_ms": float(np.percentile(encode_ns, 50)) / 1e6,
        "decode_p50_ms": float(np.percentile(lat[:, 3], 50)) / 1e6,
        "throughput_sent_per_s": sent / send_s,
        "frames_per_s": (len(thr) - 1) / recv_span_s if len(thr) > 1 else 0.0,
        "throughput_received": len(thr),
    }


def run(args: argparse.Namespace) -> int:
    topologies = ["router", "peer"] if args.topology == "both" else [args.topology]
    results = {t: _run_topology(t, args) for t in topologies}
    main = results.get("router", next(iter(results.values())))
    report = {
        "benchmark": "bus",
        "hop_p50_ms": main["hop_p50_ms"],
        "hop_p99_ms": main["hop_p99_ms"],
        "frames_per_s": main["frames_per_s"],
        "target_hop_p50_ms": 1.0,
        "topologies": results,
        "cpu_count": os.cpu_count(),
    }
    head = (
        "topology",
        "bytes",
        "hop p50 ms",
        "p90 ms",
        "p99 ms",
        "encode ms",
        "decode ms",
        "recv fps",
        "sent fps",
    )
    print("".join(f"{h:>11}" for h in head))
    for r in results.values():
        row = (
            r["topology"],
            r["frame_bytes"],
            *(
                f"{r[k]:.3f}"
                for k in ("hop_p50_ms", "hop_p90_ms", "hop_p99_ms", "encode_p50_ms", "decode_p50_ms")
            ),
            f"{r['frames_per_s']:.1f}",
            f"{r['throughput_sent_per_s']:.1f}",
        )
        print("".join(f"{v:>11}" for v in row))
    verdict = "met" if main["hop_p50_ms"] <= 1.0 else "NOT met"
    print(f"target hop_p50_ms <= 1.0 ({main['topology']}): {verdict}")
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0
