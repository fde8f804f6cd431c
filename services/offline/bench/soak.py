"""``pomona soak``: run the whole pipeline for M minutes and watch what grows.

Every ``--sample-s`` (30 s) it samples, per process (the router, every service instance, and this
launcher itself): resident memory (RSS, MiB), open file descriptors and threads, from ``/proc``; and per
window: capture-to-pose p50/p99 of the frames processed in it, and the frames sent (the camera's own
count, said on the bus every second: camera/status) / accounted / lost.
Writes FILE.json and a PNG of the curves beside it. A benchmark, not a test: the figures depend on the box
(the load average is recorded with each sample).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from services.launcher.pipeline import pipeline_running
from services.launcher.up_args import add_common_arguments, options_from_args
from services.runtime.plots import line_panels


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--minutes", type=float, required=True, help="how long to run (minutes)")
    p.add_argument("--out", type=Path, required=True, help="write the samples here (JSON; a PNG beside it)")
    p.add_argument("--sample-s", type=float, default=30.0, help="sampling period in seconds (default 30)")
    p.add_argument(
        "--warmup-s",
        type=float,
        default=60.0,
        help="growth is measured from the first sample at or after this (start-up allocations; default 60)",
    )


def proc_stats(pid: int) -> dict[str, float] | None:
    """RSS (MiB), open fds and threads of ``pid`` from /proc; None when it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {
        "rss_mib": int(fields["VmRSS"].split()[0]) / 1024,
        "fds": fds,
        "threads": int(fields["Threads"]),
    }


def window_latency(obs, t_from: float, t_to: float) -> dict[str, float]:
    with obs._lock:
        pairs = list(zip(obs.first.processed_at, obs.first.e2e_s, strict=False))
    e2e = np.array([e for t, e in pairs if t_from <= t < t_to])
    if e2e.size == 0:
        return {"frames": 0}
    return {
        "frames": int(e2e.size),
        "p50_s": float(np.percentile(e2e, 50)),
        "p99_s": float(np.percentile(e2e, 99)),
    }


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0 or args.sample_s <= 0:
        print("pomona soak: --minutes and --sample-s must be positive", file=sys.stderr)
        return 2
    opts = options_from_args(args)
    if args.out.parent and not args.out.parent.is_dir():
        print(f"pomona soak: --out {args.out}: no such folder {args.out.parent}", file=sys.stderr)
        return 2
    samples = []
    duration_s = args.minutes * 60
    with pipeline_running(opts) as (pipe, obs):
        pipe.start_camera()
        t0 = time.monotonic()
        t_prev = t0
        n_samples = int(duration_s // args.sample_s)
        for k in tqdm(range(n_samples + 1), desc="soak", unit="sample", mininterval=args.sample_s):
            if k:
                time.sleep(max(0.0, t0 + k * args.sample_s - time.monotonic()))
            now = time.monotonic()
            procs = {"router": pipe.router.pid, "launcher": os.getpid()}
            procs.update({p.instance: p.proc.pid for p in pipe.procs})
            totals = obs.first.ledger.totals()
            samples.append(
                {
                    "t_s": round(now - t0, 1),
                    "load_avg_1m": os.getloadavg()[0],
                    "processes": {name: proc_stats(pid) for name, pid in procs.items()},
                    "window": window_latency(obs, t_prev, now),
                    "frames_sent_so_far": obs.camera_sent() or 0,
                    "accounted": sum(totals.values()),
                    "processed": totals.get("processed", 0),
                    "dropped": totals.get("dropped", 0),
                    "lost": totals.get("lost", 0),
                }
            )
            t_prev = now
            dead = pipe.dead()
            if dead:
                print(f"{dead[0].instance} exited with code {dead[0].proc.returncode}: soak stopped")
                break
        pipe.stop_camera()
        obs.wait_final_status(timeout_s=2.0)  # the camera's own count of this run, on the bus
        obs.drain(timeout_s=obs.ledgers.lost_after_s + 1.0)
        totals = obs.first.ledger.totals()
        final = {
            "frames_sent": obs.camera_sent(),
            "accounted": sum(totals.values()),
            "processed": totals.get("processed", 0),
            "dropped": totals.get("dropped", 0),
            "lost": totals.get("lost", 0),
            "drops_by_reason": obs.first.ledger.drops_by_reason(),
            "duplicates": obs.first.duplicates,
        }
    names = sorted({n for s in samples for n in s["processes"]})

    settled = [s for s in samples if s["t_s"] >= min(args.warmup_s, samples[-1]["t_s"])]

    def growth(key: str) -> dict[str, float]:
        out = {}
        for n in names:
            vals = [s["processes"][n][key] for s in settled if s["processes"].get(n)]
            if len(vals) >= 2:
                out[n] = round(vals[-1] - vals[0], 2)
        return out

    result = {
        "minutes": args.minutes,
        "sample_s": args.sample_s,
        "rate_hz": args.rate_hz or 5.0,
        "final": final,
        "warmup_s": args.warmup_s,
        "growth_after_warmup": {k: growth(k) for k in ("rss_mib", "fds", "threads")},
        "samples": samples,
    }
    args.out.write_text(json.dumps(result, indent=2))
    png = args.out.with_suffix(".png")
    x = [s["t_s"] / 60 for s in samples]

    def series(key: str) -> dict[str, list[float]]:
        return {n: [(s["processes"].get(n) or {}).get(key, float("nan")) for s in samples] for n in names}

    line_panels(
        png,
        f"pomona soak: {args.minutes:g} min at {result['rate_hz']:g} Hz",
        x,
        [
            ("RSS per process", "MiB", series("rss_mib")),
            ("open fds per process", "count", series("fds")),
            ("threads per process", "count", series("threads")),
            (
                "capture-to-pose per window",
                "s",
                {
                    "p50": [s["window"].get("p50_s", float("nan")) for s in samples],
                    "p99": [s["window"].get("p99_s", float("nan")) for s in samples],
                },
            ),
        ],
    )
    print(f"\nafter the {args.warmup_s:g} s warm-up, first -> last sample:")
    print(f"{'process':<22} {'RSS MiB':>20} {'fds':>10} {'threads':>10}")
    for n in names:
        first = next((s["processes"][n] for s in settled if s["processes"].get(n)), None)
        last = next((s["processes"][n] for s in reversed(samples) if s["processes"].get(n)), None)
        if first and last:
            print(
                f"{n:<22} {first['rss_mib']:>8.1f} -> {last['rss_mib']:<8.1f} "
                f"{first['fds']:>4} -> {last['fds']:<4} {first['threads']:>4} -> {last['threads']:<4}"
            )
    print("window  frames  p50 s   p99 s   load")
    for s in samples[1:]:
        w = s["window"]
        print(
            f"{s['t_s'] / 60:5.1f}m  {w['frames']:6d}  {w.get('p50_s', float('nan')):.3f}   "
            f"{w.get('p99_s', float('nan')):.3f}   {s['load_avg_1m']:.1f}"
        )
    f = final
    print(
        f"frames sent {f['frames_sent']}, accounted {f['accounted']}: processed {f['processed']}, "
        f"dropped {f['dropped']} {f['drops_by_reason']}, lost {f['lost']}, processed twice {f['duplicates']}"
    )
    print(f"wrote {args.out} and {png}")
    return 0
