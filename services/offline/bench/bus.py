"""Benchmark: one-way hop of a 640x480 RGB-D Frame between two processes, Pomona beside raw Zenoh.

The publisher (this process) and the subscriber (a child process) talk over real Zenoh sessions on
127.0.0.1, either directly (``peer``: the subscriber listens, the publisher connects) or through a Zenoh
router in a third process (``router``: the deployed topology). Four ways of moving the same payload take
turns frame by frame in the same sessions, so they share the box's load:

- ``pomona``: ``codec.encode`` + ``ZenohBus.put`` (a shared-memory buffer) -> ``to_bytes`` + strict decode;
- ``pomona_bytes``: the same with shared memory off (plain bytes, what another host gets);
- ``raw_bytes``: raw Zenoh ``put`` of a ready ``bytes`` object of the same size -> ``to_bytes``;
- ``raw_shm``: raw Zenoh, a shared-memory buffer filled from that ``bytes`` object -> ``to_bytes``.

Hop = the receiver's time when it holds the result (a decoded Frame, or the bytes) minus the sender's
time before encoding (Pomona) or before ``put``/allocation (raw). Both clocks are the host's ``time_ns``.
The ratio Pomona/raw is taken between p50s of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m

MODES = ("pomona", "pomona_bytes", "raw_bytes", "raw_shm")
GOAL_RATIO = 1.25  # Pomona's hop p50 / raw Zenoh's


def key_of(mode: str) -> str:
    return keys.FRAME.key("bench", mode.replace("_", "-"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("bench-bus.json"), help="JSON results file")
    p.add_argument(
        "--frames", type=int, default=200, help="frames per mode for the latency run (default 200)"
    )
    p.add_argument("--rate-hz", type=float, default=30.0, help="send rate of the latency run (default 30)")
    p.add_argument("--throughput-s", type=float, default=2.0, help="seconds of the flat-out run (default 2)")
    p.add_argument("--topology", choices=["router", "peer", "both"], default="both")


def free_port() -> int:
    """Outside the ephemeral range, as every local pipeline's ports (services/launcher/ports.py says why)."""
    from services.launcher.ports import free_port as pick

    return pick()


def make_frame(frame_id: int, rng: np.random.Generator) -> m.Frame:
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, "bench", "cam0", frame_id, time.time_ns()),
        color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
        depth=rng.integers(300, 1500, (480, 640), dtype=np.uint16),
        depth_scale_m=0.001,
        intrinsics=m.CameraIntrinsics(fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=640, height=480),
    )


def _subscriber_main(endpoint_args: list[str]) -> None:
    """Child: one line per sample: mode, seq, send_ns, done_ns, work_ns (decode, or to_bytes for raw)."""
    from services.runtime.bus import ZenohBus, keep_big_buffers
    from services.runtime.config import BusConfig

    keep_big_buffers()  # a subscriber process, as a service's would be
    mode, role, endpoint = endpoint_args
    cfg = BusConfig(
        mode=mode,
        connect=[endpoint] if role == "connect" else [],
        listen=[endpoint] if role == "listen" else [],
    )
    bus = ZenohBus(cfg)
    out = sys.stdout

    def on_pomona(name: str):
        def cb(key: str, payload: bytes) -> None:
            t0 = time.time_ns()
            msg = codec.decode(payload, m.Frame)
            done = time.time_ns()
            out.write(f"{name} {msg.header.frame_id} {msg.header.stamp_ns} {done} {done - t0}\n")

        return cb

    def on_raw(name: str):
        def cb(sample) -> None:
            arrived = time.time_ns()
            data = sample.payload.to_bytes()
            done = time.time_ns()
            seq, sent = np.frombuffer(sample.attachment.to_bytes(), "<i8")
            assert len(data) > 0
            out.write(f"{name} {seq} {sent} {done} {done - arrived}\n")

        return cb

    subs = [bus.subscribe(key_of(name), on_pomona(name)) for name in ("pomona", "pomona_bytes")]
    subs += [bus.session.declare_subscriber(key_of(name), on_raw(name)) for name in ("raw_bytes", "raw_shm")]
    print("READY", flush=True)
    sys.stdin.read()  # parent closes stdin to stop us
    out.flush()
    bus.close()
    os._exit(0)  # zenoh's threads can hold interpreter exit


def _run_topology(topology: str, args: argparse.Namespace) -> dict:
    import zenoh

    from services.runtime.bus import ZenohBus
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
            "import sys; from services.offline.bench.bus import _subscriber_main as s; s(sys.argv[1:])",
            *sub_args,
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert child.stdout is not None and child.stdin is not None
    assert child.stdout.readline().strip() == "READY"
    bus = ZenohBus(pub_cfg)
    plain = ZenohBus(BusConfig(**{**pub_cfg.__dict__, "shm_threshold_bytes": 0}))
    if bus.shm_provider is None:
        print("note: no zenoh shared memory here; 'pomona' and 'raw_shm' go as plain bytes")
    rng = np.random.default_rng(0)
    frame = make_frame(0, rng)
    raw_payload = codec.encode(frame)  # the same size; raw modes send it as it is
    raw_pubs = {name: bus._publisher(keys.FRAME, key_of(name)) for name in ("raw_bytes", "raw_shm")}
    shm = bus.shm_provider
    encode_ns: dict[str, list[int]] = {"pomona": [], "pomona_bytes": []}
    time.sleep(1.0)  # let the sessions meet and the subscriptions propagate

    def send(mode: str, seq: int) -> None:
        t0 = time.time_ns()
        if mode in encode_ns:
            frame.header.frame_id, frame.header.stamp_ns = seq, t0
            payload = codec.encode(frame)
            encode_ns[mode].append(time.time_ns() - t0)
            (bus if mode == "pomona" else plain).put(keys.FRAME, key_of(mode), payload)
            return
        attachment = np.array([seq, t0], "<i8").tobytes()
        if mode == "raw_shm" and shm is not None:
            buf = shm.alloc(len(raw_payload), zenoh.shm.GarbageCollect())
            buf[:] = raw_payload
            raw_pubs[mode].put(buf, attachment=attachment)
        else:
            raw_pubs[mode].put(raw_payload, attachment=attachment)

    try:
        # Latency: a steady rate well under saturation, the four modes taking turns.
        period = 1.0 / args.rate_hz
        t_next = time.perf_counter()
        for i in range(args.frames):
            for mode in MODES:
                send(mode, i)
                t_next += period
                time.sleep(max(0.0, t_next - time.perf_counter()))
        time.sleep(0.5)
        # Throughput: Pomona flat out, frames topic QoS (congestion drops).
        t0 = time.perf_counter()
        sent = 0
        while time.perf_counter() - t0 < args.throughput_s:
            send("pomona", args.frames + sent)
            sent += 1
        send_s = time.perf_counter() - t0
        time.sleep(1.0)
        shm_puts, shm_fallbacks = bus.shm_puts, bus.shm_fallbacks
    finally:
        bus.close()
        plain.close()
        child.stdin.close()
        lines = child.stdout.read().split("\n")
        child.wait(10)
        if router is not None:
            router.terminate()
            router.wait(10)
    rows: dict[str, list[list[int]]] = {mode: [] for mode in MODES}
    for ln in lines:
        parts = ln.split()
        if len(parts) == 5:
            rows[parts[0]].append([int(x) for x in parts[1:]])
    result: dict = {"topology": topology, "frame_bytes": len(raw_payload), "shm_puts": shm_puts}
    result["shm_fallbacks"] = shm_fallbacks
    for mode in MODES:
        a = np.array(rows[mode], np.int64).reshape(-1, 4)
        lat = a[a[:, 0] < args.frames]
        hop_ms = (lat[:, 2] - lat[:, 1]) / 1e6
        r = {
            "sent": args.frames,
            "received": len(lat),
            "hop_p50_ms": float(np.percentile(hop_ms, 50)) if len(lat) else float("nan"),
            "hop_p90_ms": float(np.percentile(hop_ms, 90)) if len(lat) else float("nan"),
            "hop_p99_ms": float(np.percentile(hop_ms, 99)) if len(lat) else float("nan"),
            # The receiver's own work: strict decode (Pomona, after the bus's to_bytes), to_bytes (raw).
            "receive_p50_ms": float(np.percentile(lat[:, 3], 50)) / 1e6 if len(lat) else float("nan"),
        }
        if mode in encode_ns:
            r["encode_p50_ms"] = float(np.percentile(encode_ns[mode], 50)) / 1e6
        if mode == "pomona":
            thr = a[a[:, 0] >= args.frames]
            span_s = (thr[-1, 2] - thr[0, 2]) / 1e9 if len(thr) > 1 else float("nan")
            r["throughput_sent_per_s"] = sent / send_s
            r["frames_per_s"] = (len(thr) - 1) / span_s if len(thr) > 1 else 0.0
        result[mode] = r
    p50 = {mode: result[mode]["hop_p50_ms"] for mode in MODES}
    result["ratio_pomona_to_raw_bytes"] = p50["pomona"] / p50["raw_bytes"]
    result["ratio_pomona_to_raw_shm"] = p50["pomona"] / p50["raw_shm"]
    result["ratio_pomona_bytes_to_raw_bytes"] = p50["pomona_bytes"] / p50["raw_bytes"]
    return result


def run(args: argparse.Namespace) -> int:
    from services.runtime.bus import keep_big_buffers

    keep_big_buffers()  # as every service process does at its start (services.runtime.entry)
    topologies = ["router", "peer"] if args.topology == "both" else [args.topology]
    results = {t: _run_topology(t, args) for t in topologies}
    main = results.get("router", next(iter(results.values())))
    report = {
        "benchmark": "bus",
        "hop_p50_ms": main["pomona"]["hop_p50_ms"],
        "hop_p99_ms": main["pomona"]["hop_p99_ms"],
        "raw_bytes_hop_p50_ms": main["raw_bytes"]["hop_p50_ms"],
        "raw_shm_hop_p50_ms": main["raw_shm"]["hop_p50_ms"],
        "ratio_pomona_to_raw_bytes": main["ratio_pomona_to_raw_bytes"],
        "ratio_pomona_to_raw_shm": main["ratio_pomona_to_raw_shm"],
        "frames_per_s": main["pomona"]["frames_per_s"],
        "goal_ratio": GOAL_RATIO,
        "topologies": results,
        "cpu_count": os.cpu_count(),
        "loadavg": os.getloadavg(),
    }
    head = ("topology", "mode", "received", "hop p50 ms", "p90 ms", "p99 ms", "encode ms", "decode/copy")
    print("".join(f"{h:>13}" for h in head))
    for r in results.values():
        for mode in MODES:
            x = r[mode]
            enc = f"{x['encode_p50_ms']:.3f}" if "encode_p50_ms" in x else "-"
            row = (
                r["topology"],
                mode,
                f"{x['received']}/{x['sent']}",
                *(f"{x[k]:.3f}" for k in ("hop_p50_ms", "hop_p90_ms", "hop_p99_ms")),
                enc,
                f"{x['receive_p50_ms']:.3f}",
            )
            print("".join(f"{v:>13}" for v in row))
        print(
            f"{r['topology']}: {r['frame_bytes']} bytes; pomona/raw_bytes {r['ratio_pomona_to_raw_bytes']:.2f}, "
            f"pomona/raw_shm {r['ratio_pomona_to_raw_shm']:.2f}, pomona_bytes/raw_bytes "
            f"{r['ratio_pomona_bytes_to_raw_bytes']:.2f}; flat out {r['pomona']['frames_per_s']:.0f} "
            f"frames/s received; {r['shm_puts']} shm puts, {r['shm_fallbacks']} fallbacks"
        )
    for name in ("raw_bytes", "raw_shm"):
        ratio = main[f"ratio_pomona_to_{name}"]
        verdict = "met" if ratio <= GOAL_RATIO else "NOT met"
        print(f"goal pomona/{name} p50 <= {GOAL_RATIO} ({main['topology']}): {ratio:.2f} {verdict}")
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0
