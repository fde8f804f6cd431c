"""``pomona bench pipeline``: the real pipeline (router + one process per service) on synthetic frames.

Reports per-stage and end-to-end p50/p95/p99 latency, throughput, and CPU and peak RSS of every service,
against the 0.32 s budget; writes JSON and a PNG chart. The first ``--warmup`` frames are left out of the
latency figures (model warm-up), not out of the accounting.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from services.launcher.pipeline import Observer, Pipeline
from services.launcher.up import add_common_arguments, expected_instances, options_from_args, wait_live
from services.runtime.metrics import BUDGET_S
from services.runtime.plots import bar_chart

GOALS = {"e2e_p50_s": 0.16, "e2e_p99_s": 0.32, "rss_mb": 400.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--frames", type=int, default=60, help="frames to send (default 60)")
    p.add_argument(
        "--warmup", type=int, default=5, help="first frames left out of the latency figures (default 5)"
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


def run(args: argparse.Namespace) -> int:
    if args.rate_hz is None:
        args.rate_hz = 10.0  # above the pipeline's capacity on 2 cores: measures throughput as well
    opts = options_from_args(args)
    pipe = Pipeline(opts)
    obs = None
    try:
        pipe.start_all()
        obs = Observer(pipe.endpoint, opts.robot, opts.camera)
        wait_live(pipe, obs, expected_instances(opts), timeout_s=120)
        cpu0 = {p.instance: proc_stats(p.proc.pid)[0] for p in pipe.procs}
        t0 = time.monotonic()
        obs.ledger.expect_from(0)
        pipe.start_camera([f"max_frames={args.frames}"])
        deadline = t0 + 60 + args.frames * 2
        while sum(obs.ledger.totals().values()) < args.frames and time.monotonic() < deadline:
            if time.monotonic() - t0 > args.frames / args.rate_hz + 2:
                obs.ledger.mark_expected(args.frames - 1)  # all were sent by now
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
    finally:
        codes = pipe.stop()
    # Latency of frames after the warm-up (frame ids are in order of capture).
    keep = [i for i, msg in enumerate(obs.poses) if msg.header.frame_id >= args.warmup]
    e2e = [obs.e2e_s[i] for i in keep]
    stages: dict[str, list[float]] = {}
    for i in keep:
        from services.runtime.accounting import trail_latency

        msg = obs.poses[i]
        lat = trail_latency(msg.header, msg.header.stamp_ns + int(obs.e2e_s[i] * 1e9))
        for s, v in lat.stages_s.items():
            stages.setdefault(s, []).append(v)
        stages.setdefault("bus", []).append(lat.transit_s)
    totals = obs.ledger.totals()
    span = (obs.processed_at[-1] - obs.processed_at[0]) if len(obs.processed_at) > 1 else float("nan")
    fps = (len(obs.processed_at) - 1) / span if len(obs.processed_at) > 1 else 0.0
    n_apples = [sum(1 for g in msg.grasps) for msg in obs.poses]
    e = pct(e2e)
    report = {
        "benchmark": "pipeline",
        "frames_sent": args.frames,
        "rate_hz": args.rate_hz,
        "workers": opts.workers or {},
        "processed": totals.get("processed", 0),
        "dropped": totals.get("dropped", 0),
        "lost": totals.get("lost", 0),
        "drops_by_reason": obs.ledger.drops_by_reason(),
        "e2e_p50_s": e.get("p50"),
        "e2e_p95_s": e.get("p95"),
        "e2e_p99_s": e.get("p99"),
        "fps": fps,
        "frames_over_budget": int(sum(v > BUDGET_S for v in e2e)),
        "budget_s": BUDGET_S,
        "grasps_per_frame_mean": float(np.mean(n_apples)) if n_apples else 0.0,
        "stages": {s: pct(v) for s, v in stages.items()},
        "services": services,
        "exit_codes": codes,
        "goals": GOALS,
        "cpu_count": os.cpu_count(),
        "elapsed_s": elapsed_s,
    }
    obs.close()
    print(
        f"frames {args.frames} at {args.rate_hz} Hz, workers {opts.workers or 'one each'}: processed "
        f"{report['processed']}, dropped {report['dropped']} {report['drops_by_reason']}, lost {report['lost']}"
    )
    print(f"{'stage':<18} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8}")
    for s, v in report["stages"].items():
        print(f"{s:<18} {v['p50'] * 1e3:>8.1f} {v['p95'] * 1e3:>8.1f} {v['p99'] * 1e3:>8.1f}")
    if e:
        print(
            f"{'end to end':<18} {e['p50'] * 1e3:>8.1f} {e['p95'] * 1e3:>8.1f} {e['p99'] * 1e3:>8.1f}   "
            f"(goal p50 <= {GOALS['e2e_p50_s'] * 1e3:.0f}, p99 <= {GOALS['e2e_p99_s'] * 1e3:.0f}; budget {BUDGET_S} s)"
        )
    print(f"throughput {fps:.2f} frames/s; {report['frames_over_budget']} frame(s) over budget")
    print(f"{'service':<22} {'cpu cores':>9} {'peak RSS MB':>12}")
    for name, v in services.items():
        print(f"{name:<22} {v['cpu_cores']:>9.2f} {v['peak_rss_mb']:>12.0f}")
    args.out.write_text(json.dumps(report, indent=2))
    chart = args.chart or args.out.with_suffix(".png")
    labels = [*report["stages"], "end to end"]
    series = {
        q: [report["stages"][s][q] * 1e3 for s in report["stages"]] + [e.get(q, 0) * 1e3]
        for q in ("p50", "p95", "p99")
    }
    if e:
        bar_chart(
            chart,
            f"pomona pipeline latency, {fps:.1f} fps, {os.cpu_count()} cores",
            labels,
            series,
            "ms",
            line=(f"budget {BUDGET_S * 1e3:.0f} ms", BUDGET_S * 1e3),
        )
    print(f"wrote {args.out} and {chart}")
    return 0
