"""``pomona bench pipeline``: the real pipeline (router + one process per service) on synthetic frames.

Reports per-stage and end-to-end p50/p95/p99 latency, throughput, and CPU and peak RSS of every service,
against the 0.32 s budget; writes JSON and a PNG chart. The first ``--warmup`` frames are left out of the
latency figures (model warm-up), not out of the accounting. ``--compare recognition=1,2`` runs the
benchmark once per worker count and reports the throughput ratio.

``--source synthetic`` (default): the camera renders each frame (its rendering is before the capture
stamp, so outside end-to-end, and reported on its own). ``--source replay``: the same synthetic frames
are rendered into a folder first and the camera replays them from memory at the rate, so the camera costs
what a camera driver costs. Afterwards the same frames go through the in-process chain (``pomona infer``'s
``infer_frame``, same models and threads, same pacing) and the report gives pipeline e2e / in-process per
frame: what running as microservices costs. Per-stage CPU seconds per frame give a table of frames/s an N-core box would sustain.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from proto.v1 import messages as m
from services.launcher.pipeline import pipeline_running
from services.launcher.processes import PipelineOptions
from services.launcher.up_args import add_common_arguments, options_from_args
from services.runtime.accounting import trail_latency
from services.runtime.metrics import BUDGET_S, CAMERA_SOURCE_SECONDS, PROCESSING_SECONDS
from services.runtime.plots import bar_chart

GOALS = {"e2e_p50_s": 0.16, "e2e_p99_s": 0.32, "rss_mb": 400.0}
# Issue 12's goals on 2 cores at 10 frames/s (replay) and 5 frames/s (synthetic camera).
REPLAY_GOALS = {"e2e_p50_s": 0.08, "e2e_p99_s": 0.16, "bus_share": 0.05, "inprocess_ratio": 1.25}
SYNTHETIC_GOALS = {"e2e_p50_s": 0.10}
CORES = (2, 4, 8)
# Stages every frame goes through (the arm controller only sees pick commands).
FRAME_PATH = ("camera_ingest", "recognition", "cloud_processing", "grasp_estimation", "pose_consumer")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--frames", type=int, default=60, help="frames to send (default 60)")
    p.add_argument(
        "--warmup", type=int, default=5, help="first frames left out of the latency figures (default 5)"
    )
    p.add_argument(
        "--compare",
        default="",
        metavar="STAGE=A,B",
        help="run once per worker count of STAGE (e.g. recognition=1,2) and report the fps ratio",
    )
    p.add_argument(
        "--source",
        choices=["synthetic", "replay"],
        default="synthetic",
        help="synthetic: the camera renders; replay: pre-rendered frames from memory (default synthetic)",
    )
    p.add_argument(
        "--replay-dir",
        type=Path,
        default=None,
        help="folder (color/, depth/, intrinsics.json) to replay; default: render --frames frames first",
    )
    p.add_argument(
        "--no-inprocess", action="store_true", help="skip the in-process chain run (and the ratio)"
    )
    p.add_argument("--out", type=Path, default=Path("bench-pipeline.json"), help="JSON results")
    p.add_argument("--chart", type=Path, default=None, help="PNG chart (default: next to --out)")


def proc_stats(pid: int) -> tuple[float, float]:
    """(CPU seconds used so far, peak RSS MB) of a live process, from /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        with open(f"/proc/{pid}/status") as f:
            hwm = next((ln for ln in f if ln.startswith("VmHWM:")), "VmHWM: 0 kB")
        return cpu_s, int(hwm.split()[1]) / 1024
    except (OSError, IndexError, ValueError):
        return float("nan"), float("nan")


def pct(values, qs=(50, 95, 99)) -> dict[str, float]:
    a = np.asarray(values, float)
    return {f"p{q}": float(np.percentile(a, q)) for q in qs} if a.size else {}


def scrape_histogram(port: int, name: str) -> tuple[float, float]:
    """(sum, count) of a histogram on a service's /metrics, or (nan, 0) when it cannot be read."""
    total, count = float("nan"), 0.0
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2) as r:
            text = r.read().decode()
    except OSError:
        return total, count
    for line in text.splitlines():
        if line.startswith(f"{name}_sum{{") or line.startswith(f"{name}_sum "):
            total = float(line.rsplit(" ", 1)[1])
        elif line.startswith(f"{name}_count{{") or line.startswith(f"{name}_count "):
            count = float(line.rsplit(" ", 1)[1])
    return total, count


def render_frames(
    n: int, folder: Path | None, source=None
) -> list[tuple[np.ndarray, np.ndarray, m.CameraIntrinsics]]:
    """The first ``n`` frames of ``source`` (default: the synthetic camera with its default config, the
    frames the pipeline sees); written as a replayable folder when ``folder`` is given."""
    import cv2
    from tqdm import tqdm

    from services.camera_ingest.config import SyntheticSourceConfig
    from services.camera_ingest.sources import SyntheticSource

    src = source or SyntheticSource(SyntheticSourceConfig())
    out = []
    if folder is not None:
        (folder / "color").mkdir(parents=True, exist_ok=True)
        (folder / "depth").mkdir(parents=True, exist_ok=True)
    for k in tqdm(range(n), desc="rendering frames", unit="frame", leave=False):
        raw = src.read()
        out.append((raw.color, raw.depth, raw.intrinsics))
        if folder is not None:
            cv2.imwrite(str(folder / "color" / f"{k:05d}.png"), cv2.cvtColor(raw.color, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(folder / "depth" / f"{k:05d}.png"), raw.depth)
    if folder is not None:
        i = out[0][2]
        (folder / "intrinsics.json").write_text(
            json.dumps({"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width, "height": i.height})
        )
    return out


def load_frames(folder: Path) -> list[tuple[np.ndarray, np.ndarray, m.CameraIntrinsics]]:
    from services.camera_ingest.config import FolderSourceConfig
    from services.camera_ingest.sources import FolderSource

    src = FolderSource(FolderSourceConfig(path=str(folder), loop=False))
    out = []
    while (raw := src.read()) is not None:
        out.append((raw.color, raw.depth, raw.intrinsics))
    return out


def in_process(opts: PipelineOptions, frames: list, n: int, rate_hz: float, warmup: int) -> dict:
    """The same frames through ``infer_frame`` (one process, no bus), paced at ``rate_hz`` like the camera.

    Models and threads as the services load them (their configs and ``--set`` overrides).
    """
    from services.grasp_estimation.config import GraspEstimationConfig
    from services.grasp_estimation.estimators import estimator_from_config
    from services.infer import infer_frame
    from services.recognition.config import RecognitionConfig
    from services.recognition.model import DasnetModel
    from services.runtime.config import load_config, parse_set_options
    from services.runtime.paths import models_dir

    def cfg(cls, service):
        return load_config(cls, opts.configs.get(service), parse_set_options(opts.sets.get(service, [])))

    rc, gc = cfg(RecognitionConfig, "recognition"), cfg(GraspEstimationConfig, "grasp_estimation")
    dasnet = DasnetModel.load(
        Path(rc.model_path) if rc.model_path else models_dir() / "dasnet.onnx",
        intra_op_threads=rc.intra_op_threads,
        score_threshold=None if rc.score_threshold < 0 else rc.score_threshold,
        inference=rc.inference,
        tile_overlap_px=rc.tile_overlap_px,
        allow_spinning=rc.allow_spinning,
    )
    estimator = estimator_from_config(gc)
    total_s: dict[int, float] = {}
    stages: dict[str, list[float]] = {}
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    for k in range(n):
        color, depth, intr = frames[k % len(frames)]
        r = infer_frame(color, depth, intr, 0.001, dasnet, estimator, seed=k)
        if k >= warmup:
            total_s[k] = r["timing_s"]["total"]
            for s_, v in r["timing_s"].items():
                if s_ != "total":
                    stages.setdefault(s_, []).append(v)
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
    return {
        "total_s": total_s,
        "stages": {s_: pct(v) for s_, v in stages.items()},
        "p": pct(list(total_s.values())),
    }


def capacity_table(cpu_s_per_frame: dict[str, float]) -> dict:
    """Frames/s an N-core box sustains per stage if the stage had every core (N / CPU s per frame), and
    for the whole pipeline on one box (N / the sum over stages)."""
    table = {str(n): {s_: n / v for s_, v in cpu_s_per_frame.items() if v > 0} for n in CORES}
    total = sum(cpu_s_per_frame.values())
    for n in CORES:
        table[str(n)]["pipeline"] = n / total if total > 0 else float("nan")
    return table


def measure(opts: PipelineOptions, frames: int, rate_hz: float, warmup: int) -> dict:
    """Start the pipeline, send ``frames`` at ``rate_hz``, wait for every outcome, stop; the figures."""
    with pipeline_running(opts) as (pipe, obs):
        cpu0 = {p.instance: proc_stats(p.proc.pid)[0] for p in pipe.procs}
        load0 = os.getloadavg()
        t0 = time.monotonic()
        camera = pipe.start_camera([f"max_frames={frames}"])
        camera_cpu_first = None  # the camera's CPU when its first frame is out: start-up left out
        deadline = t0 + 60 + frames * 2
        while sum(obs.first.ledger.totals().values()) < frames and time.monotonic() < deadline:
            if camera_cpu_first is None and sum(obs.first.ledger.totals().values()) >= 1:
                camera_cpu_first = proc_stats(camera.proc.pid)[0]
            newest = obs.newest_life()
            if newest is not None and newest.frames_sent >= frames:
                obs.expect_sent()  # the camera's own word that its frames are out (not a clock guess)
            obs.first.ledger.expire()
            if pipe.dead():
                raise RuntimeError(f"{pipe.dead()[0].instance} died; logs in {opts.log_dir}")
            time.sleep(0.1)
        obs.first.ledger.expire(final=True)
        elapsed_s = time.monotonic() - t0
        load1 = os.getloadavg()
        services = {}
        stage_cpu: dict[str, float] = {}
        stage_n: dict[str, int] = {}
        for p in pipe.procs:
            cpu_s, rss_mb = proc_stats(p.proc.pid)
            # CPU per message the instance processed (its processing histogram's count): a frame dropped
            # as stale before inference costs next to nothing, so per frame sent would flatter a stage.
            handled = scrape_histogram(p.metrics_port, PROCESSING_SECONDS)[1]
            if p.service not in FRAME_PATH:  # the arm handles a few commands, not frames: per frame sent
                handled = frames
            if p is camera:
                base, n = (camera_cpu_first or 0.0), max((handled or frames) - 1, 1)
            else:
                base, n = cpu0.get(p.instance, 0.0), max(handled or frames, 1)
            services[p.instance] = {
                "cpu_cores": (cpu_s - base) / elapsed_s,
                "messages_processed": handled,
                "cpu_s_per_frame": (cpu_s - base) / n,
                "peak_rss_mb": rss_mb,
            }
            stage_cpu[p.service] = stage_cpu.get(p.service, 0.0) + (cpu_s - base)
            stage_n[p.service] = stage_n.get(p.service, 0) + n
        cpu_per_frame = {s_: stage_cpu[s_] / stage_n[s_] for s_ in stage_cpu}  # workers together
        source_sum_s, source_n = scrape_histogram(camera.metrics_port, CAMERA_SOURCE_SECONDS)
        bus_bytes, bus_bytes_by_instance = bus_received_bytes(pipe)
        pipe.stop_camera()
        obs.wait_final_status(timeout_s=2.0)
        camera_sent = obs.camera_sent()  # this run's camera lives' own count (camera/status)
        codes = pipe.stop()
    e2e, stages = [], {}
    e2e_by_frame = {}
    hops: dict[str, list[float]] = {}
    cam = obs.first  # the one camera of the bench
    for msg, e2e_s in zip(cam.poses, cam.e2e_s):
        if msg.header.frame_id < warmup:
            continue
        e2e.append(e2e_s)
        e2e_by_frame[msg.header.frame_id] = e2e_s
        lat = trail_latency(msg.header, msg.header.stamp_ns + int(e2e_s * 1e9))
        for s, v in lat.stages_s.items():
            stages.setdefault(s, []).append(v)
        stages.setdefault("bus", []).append(lat.transit_s)
        # The bus per hop: a stage's receive minus the previous stage's publish (encode, Zenoh, wake-up).
        prev, prev_pub = "capture", msg.header.stamp_ns
        for st_ in msg.header.trail:
            hops.setdefault(f"{prev}->{st_.stage}", []).append(max(0, st_.recv_ns - prev_pub) / 1e9)
            prev, prev_pub = st_.stage, st_.pub_ns
        hops.setdefault(f"{prev}->observer", []).append(
            max(0, msg.header.stamp_ns + int(e2e_s * 1e9) - prev_pub) / 1e9
        )
    totals = cam.ledger.totals()
    span = (cam.processed_at[-1] - cam.processed_at[0]) if len(cam.processed_at) > 1 else 0.0
    e = pct(e2e)
    return {
        "benchmark": "pipeline",
        "frames_requested": frames,
        "frames_sent": camera_sent,
        "rate_hz": rate_hz,
        "workers": dict(opts.workers),
        "processed": totals.get("processed", 0),
        "dropped": totals.get("dropped", 0),
        "lost": totals.get("lost", 0),
        "drops_by_reason": cam.ledger.drops_by_reason(),
        "e2e_p50_s": e.get("p50"),
        "e2e_p95_s": e.get("p95"),
        "e2e_p99_s": e.get("p99"),
        "fps": (len(cam.processed_at) - 1) / span if span > 0 else 0.0,
        "frames_over_budget": int(sum(v > BUDGET_S for v in e2e)),
        "budget_s": BUDGET_S,
        "fruits_per_frame_mean": float(np.mean([len(msg.grasps) for msg in cam.poses])) if cam.poses else 0.0,
        "stages": {s: pct(v) for s, v in stages.items()},
        "bus_hops": {h: pct(v) for h, v in hops.items()},
        "bus_share_p50": (pct(stages["bus"])["p50"] / e["p50"]) if stages.get("bus") and e else None,
        "camera_source_mean_s": source_sum_s / source_n if source_n else None,
        "services": services,
        "cpu_s_per_frame": cpu_per_frame,
        "capacity_fps": capacity_table(cpu_per_frame),
        "loadavg_start": load0,
        "loadavg_end": load1,
        "e2e_by_frame": e2e_by_frame,
        "exit_codes": codes,
        "goals": GOALS,
        "cpu_count": os.cpu_count(),
        "elapsed_s": elapsed_s,
        "bus_received_bytes_per_frame": {t: b / frames for t, b in bus_bytes.items()},
        "bus_received_bytes_per_frame_by_instance": {i: b / frames for i, b in bus_bytes_by_instance.items()},
    }


# -- bus bytes per frame: what every process received, from its pomona_bus_received_bytes_total ------
def bus_received_bytes(pipe) -> tuple[dict[str, float], dict[str, float]]:
    """Payload bytes received from the bus by all services together, by topic (and ``total``), and by
    instance, read from each live service's /metrics. A frame delivered to two subscribers counts twice:
    that is the cost."""
    from urllib.request import urlopen

    from prometheus_client.parser import text_string_to_metric_families

    from services.runtime.metrics import BUS_RECEIVED_BYTES

    by_topic: dict[str, float] = {}
    by_instance: dict[str, float] = {}
    for p in pipe.procs:
        if p.proc.poll() is not None:
            continue
        with urlopen(f"http://127.0.0.1:{p.metrics_port}/metrics", timeout=5) as resp:
            text = resp.read().decode()
        for family in text_string_to_metric_families(text):
            for sample in family.samples:
                if sample.name == BUS_RECEIVED_BYTES:
                    topic = sample.labels["topic"]
                    by_topic[topic] = by_topic.get(topic, 0.0) + sample.value
                    by_instance[p.instance] = by_instance.get(p.instance, 0.0) + sample.value
    by_topic["total"] = sum(by_topic.values())
    return by_topic, by_instance


def print_bus_bytes(r: dict) -> None:
    per = r.get("bus_received_bytes_per_frame") or {}
    if per:
        detail = ", ".join(f"{t} {b / 1e3:.1f}" for t, b in sorted(per.items()) if t != "total")
        print(f"bus bytes received per frame sent, all services: {per['total'] / 1e3:.1f} kB ({detail})")


def print_report(r: dict) -> None:
    print(
        f"frames {r['frames_sent']} at {r['rate_hz']} Hz, workers {r['workers'] or 'one each'}: processed "
        f"{r['processed']}, dropped {r['dropped']} {r['drops_by_reason']}, lost {r['lost']}; "
        f"{r['fruits_per_frame_mean']:.1f} fruits/frame"
    )
    print(f"{'stage':<18} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8}")
    for s, v in r["stages"].items():
        print(f"{s:<18} {v['p50'] * 1e3:>8.1f} {v['p95'] * 1e3:>8.1f} {v['p99'] * 1e3:>8.1f}")
    if r["e2e_p50_s"] is not None:
        print(
            f"{'end to end':<18} {r['e2e_p50_s'] * 1e3:>8.1f} {r['e2e_p95_s'] * 1e3:>8.1f} "
            f"{r['e2e_p99_s'] * 1e3:>8.1f}   (goal p50 <= {GOALS['e2e_p50_s'] * 1e3:.0f}, "
            f"p99 <= {GOALS['e2e_p99_s'] * 1e3:.0f}; budget {BUDGET_S * 1e3:.0f})"
        )
    print(f"throughput {r['fps']:.2f} frames/s; {r['frames_over_budget']} frame(s) over budget")
    if r.get("bus_share_p50") is not None:
        print(f"bus (transit) p50 / e2e p50: {r['bus_share_p50'] * 100:.1f} %")
        print(
            "bus per hop p50 ms: " + ", ".join(f"{h} {v['p50'] * 1e3:.1f}" for h, v in r["bus_hops"].items())
        )
    if r.get("camera_source_mean_s") is not None:
        print(
            f"camera source (rendering or replay read, before the capture stamp) mean "
            f"{r['camera_source_mean_s'] * 1e3:.1f} ms"
        )
    print(f"{'service':<22} {'cpu cores':>9} {'cpu ms/frame':>12} {'peak RSS MB':>12}")
    for name, v in r["services"].items():
        print(
            f"{name:<22} {v['cpu_cores']:>9.2f} {v['cpu_s_per_frame'] * 1e3:>12.1f} {v['peak_rss_mb']:>12.0f}"
        )
    print_bus_bytes(r)
    cap = r["capacity_fps"]
    print("frames/s an N-core box sustains (N / CPU s per frame; a stage alone on the box, or the pipeline):")
    print(f"{'stage':<18}" + "".join(f"{'N=' + n:>9}" for n in cap))
    for stage in cap[next(iter(cap))]:
        print(f"{stage:<18}" + "".join(f"{cap[n][stage]:>9.1f}" for n in cap))
    if "inprocess" in r:
        ip = r["inprocess"]
        print(
            f"in-process chain (same frames, pacing, models): p50 {ip['p']['p50'] * 1e3:.1f} ms, "
            f"p99 {ip['p']['p99'] * 1e3:.1f} ms; "
            + ", ".join(f"{s} p50 {v['p50'] * 1e3:.1f}" for s, v in ip["stages"].items())
        )
        print(
            f"pipeline e2e / in-process per frame: p50 {r['inprocess_ratio_p50']:.2f} "
            f"(ratio of p50s {r['inprocess_ratio_of_p50s']:.2f}) over {ip['frames_matched']} frames"
        )
    print(
        f"load average {' '.join(f'{x:.2f}' for x in r['loadavg_start'])} at start, "
        f"{' '.join(f'{x:.2f}' for x in r['loadavg_end'])} at end ({r['cpu_count']} cores, shared)"
    )
    goals = REPLAY_GOALS if r.get("source") == "replay" else SYNTHETIC_GOALS
    checks = {
        "e2e_p50_s": r["e2e_p50_s"],
        "e2e_p99_s": r["e2e_p99_s"],
        "bus_share": r.get("bus_share_p50"),
        "inprocess_ratio": r.get("inprocess_ratio_p50"),
    }
    for g, limit in goals.items():
        v = checks[g]
        if v is not None:
            print(f"goal {g} <= {limit}: {v:.3f} {'met' if v <= limit else 'NOT met'}")
    if r.get("source") == "replay":
        print(
            f"goal no frame over budget: {r['frames_over_budget']} {'met' if r['frames_over_budget'] == 0 else 'NOT met'}"
        )


def draw(r: dict, chart: Path) -> None:
    if r["e2e_p50_s"] is None:
        return
    labels = [*r["stages"], "end to end"]
    series = {
        q: [r["stages"][s][q] * 1e3 for s in r["stages"]] + [r[f"e2e_{q}_s"] * 1e3]
        for q in ("p50", "p95", "p99")
    }
    bar_chart(
        chart,
        f"pomona pipeline latency, {r['fps']:.1f} fps, {r['cpu_count']} cores",
        labels,
        series,
        "ms",
        line=(f"budget {BUDGET_S * 1e3:.0f} ms", BUDGET_S * 1e3),
    )


def measure_with_source(opts: PipelineOptions, args: argparse.Namespace, rate_hz: float) -> dict:
    """``measure`` with ``--source`` set up, then the in-process run of the same frames and the ratio."""
    with tempfile.TemporaryDirectory(prefix="pomona-replay-") as tmp:
        if args.replay_dir is not None:
            frames = load_frames(args.replay_dir) if not args.no_inprocess else []
            folder = args.replay_dir
        else:
            folder = Path(tmp) if args.source == "replay" else None
            need = args.source == "replay" or not args.no_inprocess
            frames = render_frames(args.frames, folder) if need else []
        o = copy.deepcopy(opts)
        if args.source == "replay":
            o.sets.setdefault("camera_ingest", []).extend(
                ['source="folder"', f'folder.path="{Path(folder).resolve()}"', "folder.preload=true"]
            )
        report = measure(o, args.frames, rate_hz, args.warmup)
    report["source"] = args.source
    if frames and not args.no_inprocess:
        ip = in_process(opts, frames, args.frames, rate_hz, args.warmup)
        both = sorted(set(ip["total_s"]) & set(report["e2e_by_frame"]))
        ratios = [report["e2e_by_frame"][k] / ip["total_s"][k] for k in both]
        ip["frames_matched"] = len(both)
        report["inprocess"] = {k: v for k, v in ip.items() if k != "total_s"}
        report["inprocess_ratio_p50"] = float(np.median(ratios)) if ratios else None
        report["inprocess_ratio_of_p50s"] = (
            report["e2e_p50_s"] / ip["p"]["p50"] if ratios and report["e2e_p50_s"] else None
        )
    return report


def run(args: argparse.Namespace) -> int:
    rate_hz = args.rate_hz or 10.0  # above the pipeline's capacity on 2 cores: measures throughput as well
    args.rate_hz = rate_hz
    opts = options_from_args(args)
    chart = args.chart or args.out.with_suffix(".png")
    if not args.compare:
        report = measure_with_source(opts, args, rate_hz)
        print_report(report)
        draw(report, chart)
        args.out.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.out} and {chart}")
        return 0
    stage, _, counts = args.compare.partition("=")
    runs = []
    for n in [int(c) for c in counts.split(",")]:
        o = copy.deepcopy(opts)
        o.workers[stage] = n
        print(f"\n=== {stage} x{n} ===")
        runs.append(measure_with_source(o, args, rate_hz))
        print_report(runs[-1])
    base = runs[0]["fps"] or float("nan")
    report = {
        "benchmark": "pipeline-compare",
        "stage": stage,
        "runs": runs,
        "fps": [r["fps"] for r in runs],
        "fps_ratio": [r["fps"] / base for r in runs],
    }
    print(
        f"\n{stage} workers {counts}: fps {', '.join(f'{r:.2f}' for r in report['fps'])}; "
        f"ratio {', '.join(f'{x:.2f}' for x in report['fps_ratio'])}"
    )
    draw(runs[-1], chart)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0
