"""``pomona bench density``: the real pipeline (router + one process per service) on trees of N apples, the
frames pre-rendered and replayed from memory (the camera costs what a driver costs), at the README's
default rate. Per N: e2e p50/p95/p99, per-stage p50/p99, CPU seconds per frame per service, frames over
the 0.32 s budget, grasps per frame. The paper's budget is per frame, whatever the tree: the goal is an
e2e p99 at N = 100 within 0.20 s and within 1.5x the p99 at N = 5 (issue 40).

N is the apples in the frame: the paper's benchmark frame (``--scene frame``, default) with N apples instead
of 5-7, or an orchard tree of N apples (``--scene orchard``: clusters, leaves in front of most, so a small
tree may show none). The grasps per frame say how many the camera saw and the pipeline posed.
"""

from __future__ import annotations

import argparse
import copy
import json
import tempfile
import time
from pathlib import Path

from services.launcher.up_args import add_common_arguments, options_from_args
from services.offline.bench.pipeline import measure, render_frames
from services.runtime.metrics import BUDGET_S

DEFAULT_NS = (5, 25, 50, 100)
GOALS = {"e2e_p99_at_max_n_s": 0.20, "p99_ratio_max_n_to_min_n": 1.5}
STAGES = ("recognition", "cloud_processing", "grasp_estimation", "pose_consumer", "bus")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument(
        "--n", default=",".join(map(str, DEFAULT_NS)), help="apples per tree (default 5,25,50,100)"
    )
    p.add_argument("--frames", type=int, default=60, help="frames per N (default 60)")
    p.add_argument("--warmup", type=int, default=5, help="first frames left out of the latencies (default 5)")
    p.add_argument("--seed", type=int, default=0, help="the scenes' seed (default 0)")
    p.add_argument(
        "--scene",
        choices=("frame", "orchard"),
        default="frame",
        help="frame: the benchmark frame with N apples (default); orchard: an orchard tree of N apples",
    )
    p.add_argument("--out", type=Path, default=Path("bench-density.json"), help="JSON results")
    p.add_argument("--chart", type=Path, default=None, help="PNG: p99 against N (default next to --out)")


def render_tree_frames(n_apples: int, frames: int, seed: int, folder: Path, scene: str = "frame") -> None:
    """``frames`` views of one scene of ``n_apples`` apples (a parked platform's shaking camera), written
    as a folder the camera replays (color/, depth/, intrinsics.json)."""
    from services.camera_ingest.config import SyntheticSourceConfig
    from services.camera_ingest.sources import TreeSource

    cfg = SyntheticSourceConfig(
        mode="tree", scene=scene, n_apples=[n_apples, n_apples], seed=seed, view_pool=0
    )
    render_frames(frames, folder, TreeSource(cfg, clock=lambda: 0.0))


def measure_density(opts, n_apples: int, args: argparse.Namespace, rate_hz: float) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"pomona-density-{n_apples}-") as tmp:
        render_tree_frames(n_apples, args.frames, args.seed, Path(tmp), args.scene)
        o = copy.deepcopy(opts)
        o.sets.setdefault("camera_ingest", []).extend(
            ['source="folder"', f'folder.path="{Path(tmp).resolve()}"', "folder.preload=true"]
        )
        r = measure(o, args.frames, rate_hz, args.warmup)
    r.pop("e2e_by_frame", None)
    return {
        "n_apples": n_apples,
        "frames": r["frames_sent"],
        "processed": r["processed"],
        "dropped": r["dropped"],
        "lost": r["lost"],
        "drops_by_reason": r["drops_by_reason"],
        "grasps_per_frame": r["fruits_per_frame_mean"],
        "e2e_s": {"p50": r["e2e_p50_s"], "p95": r["e2e_p95_s"], "p99": r["e2e_p99_s"]},
        "stages_s": {s: r["stages"].get(s, {}) for s in STAGES},
        "cpu_s_per_frame": r["cpu_s_per_frame"],
        "over_budget": r["frames_over_budget"],
        "loadavg": [r["loadavg_start"], r["loadavg_end"]],
        "elapsed_s": r["elapsed_s"],
    }


def print_table(rows: list[dict]) -> None:
    print(
        f"\n{'N':>4} {'grasps':>7} {'e2e p50':>8} {'p95':>7} {'p99':>7} {'over':>5}  stage p99 ms (rec / cloud / grasp / pose / bus)"
    )
    for r in rows:
        e, st = r["e2e_s"], r["stages_s"]
        stage_ms = " / ".join(f"{1000 * st[s]['p99']:.0f}" if st.get(s) else "-" for s in STAGES)
        print(
            f"{r['n_apples']:>4} {r['grasps_per_frame']:>7.1f} {e['p50'] or 0:>8.3f} {e['p95'] or 0:>7.3f} "
            f"{e['p99'] or 0:>7.3f} {r['over_budget']:>5}  {stage_ms}"
        )
    print(
        "CPU s per frame: "
        + "; ".join(
            f"N={r['n_apples']}: "
            + ", ".join(f"{k} {v:.3f}" for k, v in sorted(r["cpu_s_per_frame"].items()))
            for r in rows
        )
    )


def draw(rows: list[dict], path: Path) -> None:
    from services.runtime.plots import line_panels

    ns = [float(r["n_apples"]) for r in rows]
    e2e = {q: [r["e2e_s"][q] or float("nan") for r in rows] for q in ("p50", "p99")}
    e2e["budget 0.32 s"] = [BUDGET_S] * len(rows)
    e2e["goal p99 0.20 s"] = [GOALS["e2e_p99_at_max_n_s"]] * len(rows)
    stages = {s: [1000 * r["stages_s"][s].get("p99", float("nan")) for r in rows] for s in STAGES}
    line_panels(
        path,
        "pomona bench density: capture-to-pose latency against the apples on the tree",
        ns,
        [("e2e", "s", e2e), ("stage p99", "ms", stages)],
        x_unit="apples per tree",
    )


def run(args: argparse.Namespace) -> int:
    ns = [int(v) for v in args.n.split(",") if v.strip()]
    if not ns or min(ns) < 1:
        raise SystemExit(f"--n {args.n!r}: expected apple counts like 5,25,50,100")
    rate_hz = args.rate_hz or 5.0  # the README's default rate (make up)
    opts = options_from_args(args)
    t0 = time.monotonic()
    rows = []
    for n in ns:
        print(f"=== N = {n} apples ===", flush=True)
        rows.append(measure_density(opts, n, args, rate_hz))
    print_table(rows)
    p99 = {str(r["n_apples"]): r["e2e_s"]["p99"] for r in rows}
    lo, hi = p99[str(min(ns))], p99[str(max(ns))]
    report = {
        "benchmark": "density",
        "scene": args.scene,
        "rate_hz": rate_hz,
        "frames_per_n": args.frames,
        "budget_s": BUDGET_S,
        "goals": GOALS,
        "e2e_p99_s_by_n": p99,
        "stage_p99_s_by_n": {
            str(r["n_apples"]): {s: r["stages_s"][s].get("p99") for s in STAGES} for r in rows
        },
        "over_budget_by_n": {str(r["n_apples"]): r["over_budget"] for r in rows},
        "grasps_per_frame_by_n": {str(r["n_apples"]): r["grasps_per_frame"] for r in rows},
        "p99_ratio_max_n_to_min_n": (hi / lo) if lo and hi else None,
        "runs": rows,
        "elapsed_s": time.monotonic() - t0,
    }
    chart = args.chart or args.out.with_suffix(".png")
    draw(rows, chart)
    args.out.write_text(json.dumps(report, indent=2))
    ratio = report["p99_ratio_max_n_to_min_n"]
    if hi is not None and ratio is not None:
        print(f"p99 at N={max(ns)}: {hi:.3f} s, {ratio:.2f}x the p99 at N={min(ns)}")
    print(f"wrote {args.out} and {chart}")
    return 0
