"""Grasp-stage speed: pre-processing of a frame's apples, PointNet on the batch, RANSAC and Hough beside them.

``pomona bench grasp --out FILE.json [--apples 7] [--repeats 50] [--threads 1]``

The clouds are raw single-view apple clouds from the synthetic generator (condition "normal"), so the
pre-processing timing includes outlier rejection and Open3D voxel downsampling of realistic sizes. Every
figure is the wall time of one call for all ``--apples`` fruits (the median and p90 over ``--repeats``).
Targets (issue 5): pre-processing of 7 apples <= 10 ms, PointNet on a batch of 7 <= 5 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

TARGETS_MS = {"preprocess": 10.0, "pointnet": 5.0, "pointnet_network": 5.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="results JSON")
    parser.add_argument("--apples", type=int, default=7, help="fruits per frame (default 7)")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per stage (default 50)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    parser.add_argument(
        "--model", type=Path, default=None, help="PointNet ONNX (default models/pointnet.onnx)"
    )
    parser.add_argument("--seed", type=int, default=3_000_000, help="generator seed")


def _time(fn, repeats: int, warmup: int = 3) -> dict:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1000.0)
    a = np.asarray(ts)
    return {
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.percentile(a, 90)),
        "mean_ms": float(a.mean()),
    }


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.cloud_processing.preprocess import PreprocessConfig, preprocess_fruit
    from services.grasp_estimation.estimators import GRASP_METHODS, make_estimator
    from services.orchard_sim import make_fruit_clouds

    raw = make_fruit_clouds(args.apples, "normal", seed=args.seed)
    clouds = [raw["points"][i, : int(raw["counts"][i])] for i in range(args.apples)]
    cfg = PreprocessConfig()
    rng = np.random.default_rng(0)

    def prep():
        return [preprocess_fruit(c, cfg, rng) for c in clouds]

    kept = [r.points for r in prep() if r.points is not None]
    if not kept:
        print("pomona bench grasp: every generated cloud was rejected by pre-processing", file=sys.stderr)
        return 1
    batch = np.stack(kept)
    results = {}
    stages = [("preprocess", prep)]
    for m in (*GRASP_METHODS, "pointnet_network"):
        base, opts = ("pointnet", {"refine": False}) if m == "pointnet_network" else (m, {})
        try:
            est = make_estimator(base, model_path=args.model, intra_op_threads=args.threads, **opts)
        except Exception as exc:  # a missing model must not hide the other timings
            print(f"pomona bench grasp: skipping {m}: {exc}", file=sys.stderr)
            continue
        stages.append((m, lambda est=est: est.estimate(batch)))
    for name, fn in tqdm(stages, desc="bench grasp", unit="stage"):
        results[name] = _time(fn, args.repeats if name not in ("hough",) else max(5, args.repeats // 5))
    report = {
        "apples": args.apples,
        "points_per_apple_raw": [len(c) for c in clouds],
        "batch": list(batch.shape),
        "threads": args.threads,
        "results": results,
        "targets_ms": TARGETS_MS,
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(
        f"{args.apples} apples, raw points {min(report['points_per_apple_raw'])}-{max(report['points_per_apple_raw'])}"
    )
    print(f"{'stage':<12} {'median ms':>10} {'p90 ms':>10} {'target ms':>10}")
    for name, r in results.items():
        tgt = TARGETS_MS.get(name)
        mark = "" if tgt is None else ("  ok" if r["median_ms"] <= tgt else "  MISSED")
        print(
            f"{name:<12} {r['median_ms']:>10.2f} {r['p90_ms']:>10.2f} {'' if tgt is None else tgt:>10}{mark}"
        )
    print(f"wrote {args.out}")
    return 0
