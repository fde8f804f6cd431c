"""``pomona bench boxes``: the pipeline on two network boxes made on this machine (issue 21).

Two network namespaces joined by a veth pair (169.254.77.1 the sensor box, .2 the compute box; no other
address anywhere), each box's processes pinned to its own core (``taskset``), each box running
``pomona up --box ...`` with its own Zenoh router, the compute box's router dialling the sensor box's.
The link is shaped as a gigabit link (``tc netem`` 0.2 ms each way), then as a poor one (100 Mbit,
2 ms, 1 % loss); a kernel without ``sch_netem`` gets the rate from ``tbf`` and the loss from iptables,
and the JSON says what was not applied. Runs, each a fresh pair of boxes:

1. ``one_box``: every stage on the sensor box (deploy/boxes/sensor.toml), the camera fast: the
   recognition-bound throughput of one core (``fps_one_box``);
2. ``two_boxes``: the same plus deploy/boxes/compute.toml's workers: ``fps_two_boxes``;
3. ``one_box_e2e`` and ``across``: 3 Hz, all on the sensor box, then the workers only on the compute box
   (the frames cross the link, compressed; ``across_raw``: raw): ``e2e_one_box_p50_s``, ``e2e_p50_s``,
   ``e2e_p99_s``;
4. ``poor``: ``across`` on the poor link, the frames compressed (camera_ingest.link: JPEG colour, zstd
   depth), and ``poor_raw``: the same with the frames raw (``link.compress = "never"``);
5. ``failover``: both boxes' workers, the link pulled for a few seconds, then plugged back:
   ``failover_s`` (from the first frame lost to the last one, in frame time) and ``lost`` (every lost
   frame named; none outside that window);
6. ``cameras2``: ``pomona up --cameras 2 --rate-hz 3`` on one box of two cores (all stages, one
   recognition worker), and ``cameras2_w2``: the same with two recognition workers.

Each box has its own /dev/shm (``--shm-across-boxes``: the host's one, as the rig before issue 34, where
Zenoh's shared memory carried the frames past the link); the JSON says which (``shm_across_boxes``) and
the bytes each end of the link sent (``link_bytes_per_frame``: the sensor end's, per frame sent).

Every run's frames are accounted (sent = processed + dropped + lost, from the sensor box's summary).
Skips with one line (exit 0) where namespaces cannot be made (not root, no ``ip``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from services.launcher.boxes import BOXES_DIR
from services.launcher.netns import GIGABIT, POOR, Link, TwoBoxes, why_not
from services.offline.bench.trail_tap import hop_figures

# Issue 34's goals (the gigabit one was issue 21's 5 ms): a frame across 100 Mbit/s compressed, across
# gigabit, two cameras at 3 Hz on one 2-core box, throughput with a second box, failover. The link's
# added time is judged by e2e and by the link's own share (link_*_added_s: hop + codec).
GOALS = {"e2e_poor_added_s": 0.040, "link_poor_added_s": 0.040, "e2e_added_s": 0.010, "link_added_s": 0.010,
         "cameras2_e2e_p99_s": 0.32, "fps_ratio": 1.7, "failover_s": 2.0}  # fmt: skip
CAMERA_KEYS = ("frames_sent", "frames_accounted", "processed", "dropped", "lost", "processed_by")
RAW_LINK = ('camera_ingest.link.compress="never"',)  # frames cross the link raw (the comparison)

SENSOR_LEAN = """name = "sensor"
[router]
listen = ["tcp/127.0.0.1:7447", "tcp/169.254.77.1:7447"]
connect = []
[stages]
camera_ingest = 1
pose_consumer = 1
arm_controller = 1
"""
ALL_WORKERS = ("recognition", "cloud_processing", "grasp_estimation")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/bench_boxes.json"), help="JSON report")
    p.add_argument("--frames", type=int, default=60, help="frames per throughput run (default 60)")
    p.add_argument("--fast-hz", type=float, default=15.0, help="camera rate of the throughput runs")
    p.add_argument("--e2e-frames", type=int, default=30, help="frames per latency run (default 30, 3 Hz)")
    p.add_argument("--outage-s", type=float, default=4.0, help="how long the link is pulled (default 4)")
    p.add_argument(
        "--only",
        default="",
        help="comma-separated runs (one_box,two_boxes,one_box_e2e,across,across_raw,poor,poor_raw,failover,"
        "cameras2,cameras2_w2)",
    )
    p.add_argument("--log-dir", type=Path, default=None, help="logs (default: a temporary folder)")
    p.add_argument(
        "--shm-across-boxes",
        action="store_true",
        help="the boxes share the host's /dev/shm (the rig before issue 34, for comparison): Zenoh's "
        "shared memory can then carry a frame between the boxes without the link",
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        help="pomona up --set for both boxes in every run (repeatable)",
    )


def up_command(box: str | Path, extra: list[str]) -> list[str]:
    return [
        sys.executable,
        "-m",
        "services.cli",
        "up",
        "--box",
        str(box),
        "--no-monitor",
        "--metrics-port",
        "0",
        "--scene",
        "random",  # a new scene per frame: every frame has fruit to recognise (throughput, not picking)
        "--set",
        "recognition.intra_op_threads=1",  # one core per box
        *extra,
    ]


def wait_for(path: Path, pattern: str, timeout_s: float, proc: subprocess.Popen | None = None) -> re.Match:
    deadline = time.monotonic() + timeout_s
    rx = re.compile(pattern)
    while time.monotonic() < deadline:
        text = path.read_text(errors="replace") if path.exists() else ""
        found = list(rx.finditer(text))
        if found:
            return found[-1]
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(
                f"{proc.args[-1]} exited {proc.returncode} before {pattern!r}:\n{text[-2000:]}"
            )
        time.sleep(0.2)
    raise RuntimeError(f"{path}: no {pattern!r} within {timeout_s:.0f} s")


def run_boxes(
    logs: Path,
    name: str,
    link: Link,
    sensor_box: str | Path,
    compute: bool,
    frames: int,
    rate_hz: float,
    expect: list[str],
    outage_s: float = 0.0,
    timeout_s: float = 600.0,
    shm_across_boxes: bool = False,
    sets: tuple[str, ...] = (),
    sensor_cores: str | None = None,
    sensor_args: list[str] | None = None,
) -> dict:
    """One run on a fresh pair of boxes: the compute box first (when asked), then the sensor box with
    ``--frames``; its summary JSON, what the rig applied, the bytes each end of the link sent while the
    sensor box ran, and (with ``outage_s``) when the link was cut. ``sets``: ``pomona up --set`` for
    both boxes."""
    run_logs = logs / name
    summary = run_logs / "summary.json"
    extra = [a for x in sets for a in ("--set", x)]
    cores = (sensor_cores or "0", "1")  # a one-box run of two cores has the sensor box on both
    with TwoBoxes(cores=cores, private_shm=not shm_across_boxes) as rig:
        shaped = rig.shape(link)
        if compute:
            cp = rig.popen(
                "compute",
                up_command("compute", ["--log-dir", str(run_logs / "compute"), *extra]),
                run_logs / "compute.out",
            )
            wait_for(run_logs / "compute.out", r"box compute: all its services up", 240, cp)
        args = ["--frames", str(frames), "--rate-hz", str(rate_hz), "--summary", str(summary)]
        args += ["--log-dir", str(run_logs / "sensor"), *extra, *(sensor_args or [])]
        for e in expect:
            args += ["--expect", e]
        tx0 = rig.tx_bytes()
        sp = rig.popen("sensor", up_command(sensor_box, args), run_logs / "sensor.out")
        tap = [sys.executable, "-m", "services.offline.bench.trail_tap", "--connect", "tcp/127.0.0.1:7447"]
        rig.popen("sensor", [*tap, "--out", str(run_logs / "trails.jsonl")], run_logs / "tap.out")
        cut = {}
        if outage_s:
            wait_for(run_logs / "sensor.out", r"frames (1[5-9]|[2-9]\d|\d{3,}) processed", 300, sp)
            t0 = time.time()
            rig.link(False)
            time.sleep(outage_s)
            rig.link(True)
            cut = {"cut_at_unix_s": t0, "outage_s": outage_s}
        try:
            sp.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{name}: the sensor box did not finish within {timeout_s:.0f} s") from None
        if sp.returncode != 0 or not summary.exists():
            out = (run_logs / "sensor.out").read_text(errors="replace")
            raise RuntimeError(f"{name}: the sensor box exited {sp.returncode}:\n{out[-3000:]}")
        s = json.loads(summary.read_text())
        tx = {box: n - tx0[box] for box, n in rig.tx_bytes().items()}
    shaped = {**shaped, "shm_across_boxes": rig.shm_across_boxes(), "tx_bytes": tx}
    return {"summary": s, "link": shaped, "hops": hop_figures(run_logs / "trails.jsonl"), **cut}


def cam(s: dict) -> dict:
    """The first camera's part of a summary."""
    return s["cameras"][next(iter(s["cameras"]))]


def failover_window(lost_ids: list[int], rate_hz: float) -> float:
    """Seconds of frame time from the first lost frame to the last one (0: none lost)."""
    if not lost_ids:
        return 0.0
    return (max(lost_ids) - min(lost_ids) + 1) / rate_hz


def lscpu_line() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return platform.processor()
    info = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    flags = info.get("Flags", "")
    keep = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_tile") if f in flags.split()]
    return f"{info.get('Model name', '?').strip()}, {info.get('CPU(s)', '?').strip()} CPUs, flags {' '.join(keep)}"


def run(args: argparse.Namespace) -> int:
    reason = why_not()
    if reason:
        print(f"bench boxes: skipped: {reason}")
        return 0
    logs = args.log_dir or Path(tempfile.mkdtemp(prefix="pomona-boxes-"))
    logs.mkdir(parents=True, exist_ok=True)
    lean = logs / "sensor-lean.toml"
    lean.write_text(SENSOR_LEAN)
    sensor = BOXES_DIR / "sensor.toml"
    both = [f"{s}=2" for s in ALL_WORKERS]
    two_workers = logs / "one-box-2w.toml"
    two_workers.write_text(sensor.read_text().replace("recognition = 1", "recognition = 2"))
    e2e, two_cams = args.e2e_frames, ["--cameras", "2"]
    plan = {  # link, sensor box file, compute box?, frames, Hz, --expect, outage, sets, sensor cores, args
        "one_box": (GIGABIT, sensor, False, args.frames, args.fast_hz, [], 0.0, (), None, []),
        "two_boxes": (GIGABIT, sensor, True, args.frames, args.fast_hz, both, 0.0, (), None, []),
        "one_box_e2e": (GIGABIT, sensor, False, e2e, 3.0, [], 0.0, (), None, []),
        "across": (GIGABIT, lean, True, e2e, 3.0, [], 0.0, (), None, []),
        "across_raw": (GIGABIT, lean, True, e2e, 3.0, [], 0.0, RAW_LINK, None, []),
        "poor": (POOR, lean, True, e2e, 3.0, [], 0.0, (), None, []),
        "poor_raw": (POOR, lean, True, e2e, 3.0, [], 0.0, RAW_LINK, None, []),
        "failover": (GIGABIT, sensor, True, max(args.frames, 60), 5.0, both, args.outage_s, (), None, []),
        # `pomona up --cameras 2 --rate-hz 3` on one box of two cores (the recognition worker's default
        # two threads), then with two recognition workers of one thread each.
        "cameras2": (GIGABIT, sensor, False, e2e, 3.0, [], 0.0, ("recognition.intra_op_threads=2",), "0,1",
                     two_cams),
        "cameras2_w2": (GIGABIT, two_workers, False, e2e, 3.0, [], 0.0, (), "0,1", two_cams),
    }  # fmt: skip
    only = [x for x in args.only.split(",") if x]
    runs: dict[str, dict] = {}
    load0 = os.getloadavg()
    t0 = time.monotonic()
    for name, (link, box, compute, frames, rate, expect, outage, sets, cores, more) in plan.items():
        if only and name not in only:
            continue
        print(f"bench boxes: {name} ({link.name} link, {frames} frames at {rate:g} Hz) ...", flush=True)
        runs[name] = run_boxes(
            logs, name, link, box, compute, frames, rate, expect, outage,
            shm_across_boxes=args.shm_across_boxes, sets=(*args.sets, *sets), sensor_cores=cores,
            sensor_args=more,
        )  # fmt: skip
        runs[name]["rate_hz"] = rate
    codec_figures = link_codec_figures()
    report = summarise(runs)
    report.update(codec_figures)
    link_shares(report)
    report["machine"] = {
        "cpu": lscpu_line(),
        "loadavg_start": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "cores": "sensor box on core 0, compute box on core 1 (taskset)",
        "elapsed_s": round(time.monotonic() - t0, 1),
    }
    report["logs"] = str(logs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print_table(report)
    print(f"wrote {args.out}")
    return 0


def link_shares(r: dict) -> None:
    """What the link adds to a frame's e2e, apart from the load on the cores (which moves a run's e2e
    by tenths of a second on a shared box): the hop's added p50 plus, compressed, the camera's encode and
    recognition's decode (``link_codec`` p50s)."""
    c = r.get("link_codec") or {}
    codec_s = (c.get("encode_ms_p50", 0.0) + c.get("decode_ms_p50", 0.0)) / 1e3
    for hop, key, compressed in (("hop_added_s", "link_added_s", True), ("hop_raw_added_s", "link_raw_added_s", False),
                                 ("hop_poor_added_s", "link_poor_added_s", True),
                                 ("hop_poor_raw_added_s", "link_poor_raw_added_s", False)):  # fmt: skip
        if hop in r:
            r[key] = round(r[hop] + (codec_s if compressed else 0.0), 4)


def link_codec_figures(n: int = 20) -> dict:
    """The link's compression on ``n`` synthetic 640x480 frames (camera_ingest.link's defaults): bytes
    per frame on the wire, raw and compressed, and the camera's encode / recognition's decode time."""
    import numpy as np

    from proto import codec
    from proto.v1 import messages as m
    from services.orchard_sim import CameraConfig, SceneConfig, render_frame
    from services.runtime.image_transport import FrameCodec, LinkCompression, decompress

    cam = CameraConfig(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5)
    cfg = LinkCompression()
    fc = FrameCodec(cfg)
    raw_b, z_b, enc_s, dec_s = [], [], [], []
    for k in range(n):
        f = render_frame(SceneConfig(camera=cam), 1000 + k)
        frame = m.Frame(
            header=m.make_header(m.Frame.SCHEMA, "bench", "cam0", k, time.time_ns()),
            color=f.color,
            depth=f.depth_mm.astype(np.uint16),
            intrinsics=m.CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480),
        )
        t0 = time.perf_counter()
        z = codec.encode(fc.compress(frame))
        t1 = time.perf_counter()
        decompress(codec.decode(z, m.Frame))
        dec_s.append(time.perf_counter() - t1)
        enc_s.append(t1 - t0)
        raw_b.append(len(codec.encode(frame)))
        z_b.append(len(z))
    med = lambda xs: float(np.median(xs))  # noqa: E731
    return {
        "link_codec": {
            "frames": n,
            "jpeg_quality": cfg.jpeg_quality,
            "zstd_level": cfg.zstd_level,
            "raw_bytes_per_frame": round(med(raw_b)),
            "compressed_bytes_per_frame": round(med(z_b)),
            "encode_ms_p50": round(med(enc_s) * 1e3, 2),
            "decode_ms_p50": round(med(dec_s) * 1e3, 2),
            # The fastest of the n: nearest what the codec costs on a core of its own (the box is shared).
            "encode_ms_min": round(min(enc_s) * 1e3, 2),
            "decode_ms_min": round(min(dec_s) * 1e3, 2),
            "source": "synthetic 640x480 frames (services.orchard_sim, seeds 1000..), encode and decode "
            "in this process, one thread",
        }
    }


def summarise(runs: dict[str, dict]) -> dict:
    r: dict = {"runs": {}}
    for name, run in runs.items():
        s, c = run["summary"], cam(run["summary"])
        r["runs"][name] = {
            "link": run["link"],
            "rate_hz": run["rate_hz"],
            "frames_sent": c["frames_sent"],
            # What the sensor box's end sent (frames and the rest) per frame: the frames' cost on the link.
            "link_bytes_per_frame": round(run["link"]["tx_bytes"]["sensor"] / max(c["frames_sent"], 1)),
            "frames_accounted": c["frames_accounted"],
            "processed": c["processed"],
            "dropped": c["dropped"],
            "drops_by_reason": c["drops_by_reason"],
            "lost": c["lost"],
            "lost_ids": c.get("lost_ids", []),
            "fps_processed": c.get("fps_processed"),
            "e2e_s": c.get("e2e_after_warmup_s") or c["e2e_s"],  # the first 5 frames left out (warm-up)
            "e2e_all_frames_s": c["e2e_s"],
            "processed_by": c.get("processed_by", {}),
            "boxes": s.get("boxes", {}),
            # From the Detections' trails: the camera -> recognition hop (bus, routers, link) and
            # recognition's own time (decompressing included), apart from the rest of the pipeline.
            "hops": run.get("hops"),
        }
        if len(s["cameras"]) > 1:
            r["runs"][name]["per_camera"] = {
                camera: {k: x.get(k) for k in CAMERA_KEYS}
                | {"e2e_s": x.get("e2e_after_warmup_s") or x["e2e_s"]}
                for camera, x in s["cameras"].items()
            }
    g = r["runs"]
    if "one_box" in g:
        r["fps_one_box"] = g["one_box"]["fps_processed"]
    if "two_boxes" in g:
        r["fps_two_boxes"] = g["two_boxes"]["fps_processed"]
    if r.get("fps_one_box") and r.get("fps_two_boxes"):
        r["fps_ratio"] = round(r["fps_two_boxes"] / r["fps_one_box"], 3)
    if "across" in g and g["across"]["e2e_s"]:
        r["e2e_p50_s"] = g["across"]["e2e_s"]["p50"]
        r["e2e_p99_s"] = g["across"]["e2e_s"]["p99"]
    if "one_box_e2e" in g and g["one_box_e2e"]["e2e_s"]:
        r["e2e_one_box_p50_s"] = g["one_box_e2e"]["e2e_s"]["p50"]
        if "e2e_p50_s" in r:
            r["e2e_added_s"] = round(r["e2e_p50_s"] - r["e2e_one_box_p50_s"], 4)
    for run, key in (("across_raw", "e2e_raw"), ("poor", "e2e_poor"), ("poor_raw", "e2e_poor_raw")):
        if run in g and g[run]["e2e_s"]:
            r[f"{key}_p50_s"] = g[run]["e2e_s"]["p50"]
            r[f"{key}_p99_s"] = g[run]["e2e_s"]["p99"]
            if "e2e_one_box_p50_s" in r:
                r[f"{key}_added_s"] = round(r[f"{key}_p50_s"] - r["e2e_one_box_p50_s"], 4)
    # The frames' bytes on the link: compressed (across, the default) and raw (poor_raw).
    for run, key in (("across", "link_bytes_per_frame"), ("poor", "link_bytes_per_frame"),
                     ("poor_raw", "link_bytes_per_frame_raw")):  # fmt: skip
        if run in g and key not in r:
            r[key] = g[run]["link_bytes_per_frame"]
    hop = {n: (x.get("hops") or {}).get("camera_to_recognition_s") for n, x in g.items()}
    if hop.get("one_box_e2e"):  # the hop's own added time: the link's cost apart from the cores' load
        for run, key in (
            ("across", "hop_added_s"),
            ("across_raw", "hop_raw_added_s"),
            ("poor", "hop_poor_added_s"),
            ("poor_raw", "hop_poor_raw_added_s"),
        ):
            if hop.get(run):
                r[key] = round(hop[run]["p50"] - hop["one_box_e2e"]["p50"], 4)
    r["shm_across_boxes"] = any(x["link"].get("shm_across_boxes") for x in g.values())
    for run, key in (("cameras2", "cameras2"), ("cameras2_w2", "cameras2_w2")):
        per = g.get(run, {}).get("per_camera") or {}
        e2e = [x["e2e_s"] for x in per.values() if x["e2e_s"]]
        if e2e:  # the worse camera's
            r[f"{key}_e2e_p50_s"] = max(x["p50"] for x in e2e)
            r[f"{key}_e2e_p99_s"] = max(x["p99"] for x in e2e)
    if "failover" in g:
        f = g["failover"]
        r["failover_s"] = round(failover_window(f["lost_ids"], runs["failover"]["rate_hz"]), 3)
        r["lost"] = {"total": f["lost"], "ids": f["lost_ids"], "outage_s": runs["failover"].get("outage_s")}
    r["all_accounted"] = all(
        y["frames_sent"] == y["frames_accounted"]
        for x in g.values()
        for y in [x, *x.get("per_camera", {}).values()]
    )
    r["goals"] = GOALS
    return r


def print_table(r: dict) -> None:
    print(f"\n{'run':<12} {'link':<8} {'Hz':>5} {'sent':>5} {'acct':>5} {'proc':>5} {'drop':>5} {'lost':>5} "
          f"{'fps':>6} {'p50 s':>7} {'p99 s':>7} {'hop p50':>8} {'link B/frame':>12}")  # fmt: skip
    for name, x in r["runs"].items():
        e = x["e2e_s"] or {}
        hop = ((x.get("hops") or {}).get("camera_to_recognition_s") or {}).get("p50", float("nan"))
        print(
            f"{name:<12} {x['link']['link']:<8} {x['rate_hz']:>5g} {x['frames_sent']:>5} "
            f"{x['frames_accounted']:>5} {x['processed']:>5} {x['dropped']:>5} {x['lost']:>5} "
            f"{(x['fps_processed'] or 0):>6.2f} {e.get('p50', float('nan')):>7.3f} {e.get('p99', float('nan')):>7.3f}"
            f" {hop:>8.4f} {x['link_bytes_per_frame']:>12}"
        )
    for k in ("fps_one_box", "fps_two_boxes", "fps_ratio", "e2e_one_box_p50_s", "e2e_p50_s", "e2e_p99_s",
              "e2e_added_s", "e2e_poor_p50_s", "e2e_poor_p99_s", "e2e_poor_added_s", "e2e_poor_raw_p50_s",
              "e2e_poor_raw_added_s", "link_bytes_per_frame", "link_bytes_per_frame_raw", "shm_across_boxes",
              "cameras2_e2e_p50_s", "cameras2_e2e_p99_s", "cameras2_w2_e2e_p50_s", "cameras2_w2_e2e_p99_s",
              "e2e_raw_p50_s", "e2e_raw_added_s", "link_added_s", "link_raw_added_s", "link_poor_added_s",
              "link_poor_raw_added_s", "hop_added_s", "hop_raw_added_s", "hop_poor_added_s", "hop_poor_raw_added_s", "failover_s", "lost", "all_accounted",
              "link_codec"):  # fmt: skip
        if k in r:
            print(f"{k}: {r[k]}")
    not_applied = {n: x["link"]["not_applied"] for n, x in r["runs"].items() if x["link"]["not_applied"]}
    if not_applied:
        print("link shaping not applied: " + "; ".join(sorted({a for v in not_applied.values() for a in v})))
