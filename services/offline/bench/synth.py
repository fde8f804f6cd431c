"""Synthetic frame generation speed: ms per frame with truth, per stage, and clouds per second.

Measure on one core for the issue's target (<= 50 ms per 640x480 frame, >= 15 fps):
  taskset -c 0 python -m services.cli bench synth --frames 60 --json bench_synth.json
The command pins numpy/OpenCV to one thread itself (--threads 1, the default).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=60, help="frames to time (default 60)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed frames first (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--width", type=int, default=640, help="image width, px (default 640)")
    parser.add_argument("--height", type=int, default=480, help="image height, px (default 480)")
    parser.add_argument("--dense-clutter", action="store_true", help="time dense-clutter frames")
    parser.add_argument("--clouds", type=int, default=200, help="clouds per condition to time (default 200)")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")


def _stats(ms: list[float]) -> dict:
    import numpy as np

    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "max_ms": float(a.max())}


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np
    from tqdm import tqdm

    from services.orchard_sim import CONDITIONS, CameraConfig, SceneConfig, make_fruit_clouds
    from services.orchard_sim.depth_model import apply_depth_model
    from services.orchard_sim.raycast import raycast
    from services.orchard_sim.render import apple_truth, depth_noise
    from services.orchard_sim.scene import sample_scene
    from services.orchard_sim.shading import shade
    from services.orchard_sim.textures import texture_size

    cv2.setNumThreads(args.threads)
    cam = CameraConfig(width=args.width, height=args.height, cx=args.width / 2, cy=args.height / 2)
    cfg = SceneConfig(camera=cam, dense_clutter=args.dense_clutter)
    S = texture_size(cam.width, cam.height)
    stages = {k: [] for k in ("sample", "raycast", "shade", "depth_model", "truth", "total")}
    cpu_ms = []  # process CPU time per frame: the work one dedicated core does, whatever else runs
    n_apples = []
    truths = []
    for i in tqdm(range(args.warmup + args.frames), desc="frames", unit="frame"):
        c0 = time.process_time()
        t0 = time.perf_counter()
        rng = np.random.default_rng(args.seed + i)
        scene = sample_scene(cfg, rng, S)
        t1 = time.perf_counter()
        geo = raycast(scene)
        t2 = time.perf_counter()
        shade(scene, geo, rng, cfg.colour_noise)
        t3 = time.perf_counter()
        apply_depth_model(geo.z, cfg.depth, rng, **depth_noise(scene, geo.roi))
        t4 = time.perf_counter()
        _, tr = apple_truth(scene, geo, cfg.max_angle_rad)
        t5 = time.perf_counter()
        c5 = time.process_time()
        if i < args.warmup:
            continue
        cpu_ms.append((c5 - c0) * 1000)
        for k, a, b in zip(stages, (t0, t1, t2, t3, t4, t0), (t1, t2, t3, t4, t5, t5)):
            stages[k].append((b - a) * 1000)
        n_apples.append(scene.apples.n)
        truths.extend(tr)
    frame_stats = {k: _stats(v) for k, v in stages.items()}
    cpu_stats = _stats(cpu_ms)
    clouds = {}
    for cond in CONDITIONS:
        if args.clouds <= 0:
            break
        t = time.perf_counter()
        make_fruit_clouds(args.clouds, cond, args.seed)
        dt = time.perf_counter() - t
        clouds[cond] = {"clouds_per_s": args.clouds / dt, "ms_per_cloud": dt / args.clouds * 1000}
    vis = [a for a in truths if a.n_visible_px > 0]
    half = [a for a in vis if a.visible_fraction >= 0.5]
    truth_stats = {
        "apples": len(truths),
        "visible_apples": len(vis),
        "angles_clipped_share_of_visible": float(np.mean([a.angles_clipped for a in vis])) if vis else None,
        "angles_clipped_share_visible_fraction_ge_0.5": float(np.mean([a.angles_clipped for a in half]))
        if half
        else None,
        "visible_fraction_p10_p50_p90": [
            float(x) for x in np.percentile([a.visible_fraction for a in truths], [10, 50, 90])
        ]
        if truths
        else None,
    }
    med = frame_stats["total"]["median_ms"]
    result = {
        "command": "pomona bench synth",
        "resolution": [cam.width, cam.height],
        "dense_clutter": args.dense_clutter,
        "frames": args.frames,
        "mean_apples": float(np.mean(n_apples)) if n_apples else 0.0,
        "opencv_threads": args.threads,
        "cpu_affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "stages": frame_stats,
        "cpu_time_per_frame": cpu_stats,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "fps_at_median": 1000.0 / med if med > 0 else None,
        "target_ms": 50.0,
        "meets_target": med <= 50.0,
        "meets_target_cpu_time": cpu_stats["median_ms"] <= 50.0,
        "clouds": clouds,
        "truth": truth_stats,
    }
    print(f"\nsynthetic frame {cam.width}x{cam.height}, {args.frames} frames, cpus {result['cpu_affinity']}")
    print(f"{'stage':<12} {'median ms':>10} {'p90 ms':>10} {'max ms':>10}")
    for k, s in frame_stats.items():
        print(f"{k:<12} {s['median_ms']:>10.1f} {s['p90_ms']:>10.1f} {s['max_ms']:>10.1f}")
    print(
        f"{'cpu time':<12} {cpu_stats['median_ms']:>10.1f} {cpu_stats['p90_ms']:>10.1f} {cpu_stats['max_ms']:>10.1f}"
    )
    load = result["load_average"][0] if result["load_average"] else float("nan")
    print(
        f"=> {result['fps_at_median']:.1f} fps at the median wall time; target <= 50 ms: "
        f"{'met' if result['meets_target'] else 'MISSED'} (load average {load:.1f}: on a shared machine wall "
        "time includes waiting for the core; cpu time is the work itself)"
    )
    if vis:
        print(
            f"truth: {len(truths)} apples, {len(vis)} visible; angles clipped for "
            f"{100 * truth_stats['angles_clipped_share_of_visible']:.1f} % of the visible, "
            f"{100 * (truth_stats['angles_clipped_share_visible_fraction_ge_0.5'] or 0):.1f} % of those with "
            f"visible fraction >= 0.5"
        )
    if clouds:
        print(f"{'condition':<12} {'ms/cloud':>10} {'clouds/s':>10}")
        for k, s in clouds.items():
            print(f"{k:<12} {s['ms_per_cloud']:>10.2f} {s['clouds_per_s']:>10.0f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0
