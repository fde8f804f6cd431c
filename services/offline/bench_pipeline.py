"""``pomona bench pipeline``: the real pipeline (router + one process per service) on synthetic frames.

Reports per-stage and end-to-end p50/p95/p99 latency, throughput, and CPU and peak RSS of every service,
against the 0.32 s budget; writes JSON and a PNG chart. The first ``--warmup`` frames are left out of the
latency figures (model warm-up), not out of the accounting. ``--compare recognition=1,2`` runs the
benchmark once per worker count and reports the throughput ratio.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time
from pathlib import Path

import numpy as np

from services.launcher.pipeline import PipelineOptions, pipeline_running
from services.launcher.up import add_common_arguments, options_from_args
from services.runtime.accounting import trail_latency
from services.runtime.metrics import BUDGET_S
from services.runtime.plots import bar_chart

GOALS = {"e2e_p50_s": 0.16, "e2e_p99_s": 0.32, "rss_mb": 400.0}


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


def measure(opts: PipelineOptions, frames: int, rate_hz: float, warmup: int) -> dict:
    """Start the pipeline, send ``frames`` at ``rate_hz``, wait for every outcome, stop; the figures."""
    with pipeline_running(opts) as (pipe, obs):
        cpu0 = {p.instance: proc_stats(p.proc.pid)[0] for p in pipe.procs}
        t0 = time.monotonic()
        pipe.start_camera([f"max_frames={frames}"])
        deadline = t0 + 60 + frames * 2
        while sum(obs.ledger.totals().values()) < frames and time.monotonic() < deadline:
            if time.monotonic() - t0 > frames / rate_hz + 2:
                obs.ledger.mark_expected(frames - 1)  # all were sent by now
            obs.ledger.expire()
            if pipe.dead():
                raise RuntimeError(f"{pipe.dead()[0].instance} died; logs in {opts.log_dir}")
            time.sleep(0.1)
        obs.ledger.expire(final=True)
        elapsed_s = time.monotonic() - t0
        services = {}
        for p in pipe.procs:
            cpu_s, rss_mb = proc_stats(p.proc.pid)
            services[p.instance] = {
                "cpu_cores": (cpu_s - cpu0.get(p.instance, 0.0)) / elapsed_s,
                "peak_rss_mb": rss_mb,
            }
        bus_bytes, bus_bytes_by_instance = bus_received_bytes(pipe)
        codes = pipe.stop()
    e2e, stages = [], {}
    for msg, e2e_s in zip(obs.poses, obs.e2e_s):
        if msg.header.frame_id < warmup:
            continue
        e2e.append(e2e_s)
        lat = trail_latency(msg.header, msg.header.stamp_ns + int(e2e_s * 1e9))
        for s, v in lat.stages_s.items():
            stages.setdefault(s, []).append(v)
        stages.setdefault("bus", []).append(lat.transit_s)
    totals = obs.ledger.totals()
    span = (obs.processed_at[-1] - obs.processed_at[0]) if len(obs.processed_at) > 1 else 0.0
    e = pct(e2e)
    return {
        "benchmark": "pipeline",
        "frames_sent": frames,
        "rate_hz": rate_hz,
        "workers": dict(opts.workers),
        "processed": totals.get("processed", 0),
        "dropped": totals.get("dropped", 0),
        "lost": totals.get("lost", 0),
        "drops_by_reason": obs.ledger.drops_by_reason(),
        "e2e_p50_s": e.get("p50"),
        "e2e_p95_s": e.get("p95"),
        "e2e_p99_s": e.get("p99"),
        "fps": (len(obs.processed_at) - 1) / span if span > 0 else 0.0,
        "frames_over_budget": int(sum(v > BUDGET_S for v in e2e)),
        "budget_s": BUDGET_S,
        "fruits_per_frame_mean": float(np.mean([len(msg.grasps) for msg in obs.poses])) if obs.poses else 0.0,
        "stages": {s: pct(v) for s, v in stages.items()},
        "services": services,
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
    print(f"{'service':<22} {'cpu cores':>9} {'peak RSS MB':>12}")
    for name, v in r["services"].items():
        print(f"{name:<22} {v['cpu_cores']:>9.2f} {v['peak_rss_mb']:>12.0f}")
    print_bus_bytes(r)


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


def run(args: argparse.Namespace) -> int:
    rate_hz = args.rate_hz or 10.0  # above the pipeline's capacity on 2 cores: measures throughput as well
    args.rate_hz = rate_hz
    opts = options_from_args(args)
    chart = args.chart or args.out.with_suffix(".png")
    if not args.compare:
        report = measure(opts, args.frames, rate_hz, args.warmup)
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
        runs.append(measure(o, args.frames, rate_hz, args.warmup))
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
