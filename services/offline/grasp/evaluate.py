"""The paper's Tables 1-2: IoU_3D and orientation error of PointNet, RANSAC and Hough, on synthetic clouds.

``pomona eval grasp --out FILE.json [--n 300] [--clouds FILE.npz] [--kinect]``

For each condition of ``services.orchard_sim.CONDITIONS`` (and a noise sweep, σ in mm) it draws ``n``
clouds from the one generator (seeds from 2_000_000 on: never in the training pool), pre-processes them
exactly as the runtime does (``preprocess_fruit``; rejected clouds are counted, not scored), runs every
method on the same 200-point clouds and scores IoU between the spheres' axis-aligned 3D boxes and the angle
between predicted and true approach directions (services.runtime.geometry). A fit that failed scores
IoU 0. Writes FILE.json (``results[method][condition] = {"iou3d", "orientation_error_deg", "n", ...}``),
a markdown table (FILE.md) and a noise-sweep plot (FILE.png) unless told other paths.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from services.runtime import geometry

# The paper's lab Table 1 (IoU_3D) and Table 2 (PointNet orientation error, degrees); orchard Table 4.
PAPER_IOU = {
    "pointnet": {"normal": 0.94, "noise": 0.92, "outlier": 0.93, "clutter": 0.91, "combined": 0.89},
    "ransac": {"normal": 0.82, "noise": 0.71, "outlier": 0.81, "clutter": 0.74, "combined": 0.61},
    "hough": {"normal": 0.81, "noise": 0.67, "outlier": 0.79, "clutter": 0.73, "combined": 0.63},
}
PAPER_ORIENTATION_DEG = {"normal": 3.2, "noise": 5.4, "outlier": 4.6, "clutter": 4.8, "combined": 5.5}
# Rows of the tables beyond GRASP_METHODS: the network's own output, without the shipped refinement.
EVAL_VARIANTS = {"pointnet_network": ("pointnet", {"refine": False})}
DEFAULT_METHODS = ("pointnet", "pointnet_network", "ransac", "hough")
METHOD_NAMES = {
    "pointnet": "PointNet + refinement (shipped)",
    "pointnet_network": "PointNet, network only",
    "ransac": "RANSAC",
    "hough": "HT",
}
IOU_THRESHOLD = 0.75
ORIENTATION_THRESHOLD_DEG = 8.0
EVAL_SEED = 2_000_000
SWEEP_MM = (1.0, 2.0, 5.0, 10.0, 20.0)


def iou3d(centre_a: np.ndarray, radius_a, centre_b: np.ndarray, radius_b) -> np.ndarray:
    """IoU of the spheres' axis-aligned 3D boxes (``geometry.sphere_aabb_iou``); non-finite -> 0."""
    iou = geometry.sphere_aabb_iou(centre_a, radius_a, centre_b, radius_b)
    return np.nan_to_num(np.asarray(iou, np.float64), nan=0.0, posinf=0.0, neginf=0.0)


def score_estimate(g, centre: np.ndarray, radius: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> dict:
    """A GraspEstimate against the truth (centre (N, 3) m, radius (N,) m, θ, φ (N,) rad) -> summary dict."""
    iou = iou3d(g.centre_m, g.radius_m, centre, radius)
    err = np.nan_to_num(geometry.orientation_error_deg(g.theta_rad, g.phi_rad, theta, phi), nan=180.0)
    n = len(iou)
    if n == 0:
        return {"iou3d": float("nan"), "orientation_error_deg": float("nan"), "n": 0}
    return {
        "iou3d": float(iou.mean()),
        "orientation_error_deg": float(err.mean()),
        "n": int(n),
        "iou3d_median": float(np.median(iou)),
        "orientation_error_deg_median": float(np.median(err)),
        "share_iou_ge_0.75": float(np.mean(iou >= IOU_THRESHOLD)),
        "share_error_le_8deg": float(np.mean(err <= ORIENTATION_THRESHOLD_DEG)),
        "n_invalid": int(np.sum(~g.valid)),
        "centre_error_mm": float(np.mean(np.linalg.norm(g.centre_m - centre, axis=1)) * 1000),
        "radius_error_mm": float(np.mean(np.abs(g.radius_m - radius)) * 1000),
    }


def preprocess_set(
    points: np.ndarray, counts: np.ndarray | None, seed: int
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(N, P, 3) raw clouds (+ real point counts) -> (kept (K, 200, 3) float32, kept row indices, rejects)."""
    from services.cloud_processing.preprocess import PreprocessConfig, preprocess_fruit

    cfg = PreprocessConfig()
    rng = np.random.default_rng(seed)
    kept, rows, rejects = [], [], {}
    for i in range(len(points)):
        n = int(counts[i]) if counts is not None else points.shape[1]
        res = preprocess_fruit(points[i, :n], cfg, rng)
        if res.points is None:
            rejects[res.reject_reason] = rejects.get(res.reject_reason, 0) + 1
            continue
        kept.append(res.points)
        rows.append(i)
    pts = np.stack(kept) if kept else np.zeros((0, cfg.n_points, 3), np.float32)
    return pts, np.asarray(rows, np.int64), rejects


def make_sets(n: int, seed: int, sweep_mm: tuple[float, ...]) -> dict[str, dict]:
    """{condition: raw make_fruit_clouds batch} for the five conditions and the noise sweep ("noise_5mm")."""
    from tqdm import tqdm

    from services.orchard_sim import CONDITIONS, CloudSetConfig, make_fruit_clouds

    jobs = [(c, c, CloudSetConfig(), seed + i) for i, c in enumerate(CONDITIONS)]
    for j, s in enumerate(sweep_mm):
        jobs.append((f"noise_{s:g}mm", "noise", CloudSetConfig(noise_sigma_m=s / 1000.0), seed + 100 + j))
    sets = {}
    for name, cond, cfg, sd in tqdm(jobs, desc="generate clouds", unit="set"):
        sets[name] = {**make_fruit_clouds(n, cond, seed=sd, cfg=cfg), "seed": sd}
    return sets


def load_clouds(path: Path) -> dict:
    """--clouds FILE.npz -> a batch dict; names the file and field at fault."""
    try:
        z = np.load(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the clouds file: {exc}") from exc
    with z:
        need = {"points": 3, "centre": 2, "radius": 1, "theta": 1, "phi": 1}
        out = {}
        for key, ndim in need.items():
            if key not in z.files:
                raise ValueError(f"{path}: array '{key}' is missing (have {z.files})")
            out[key] = np.asarray(z[key])
            if out[key].ndim != ndim:
                raise ValueError(
                    f"{path}: array '{key}' must have {ndim} dimensions, has shape {out[key].shape}"
                )
        n = len(out["points"])
        if out["points"].shape[2] != 3 or out["centre"].shape != (n, 3):
            raise ValueError(f"{path}: 'points' must be (N, P, 3) and 'centre' (N, 3)")
        for key in ("radius", "theta", "phi"):
            if len(out[key]) != n:
                raise ValueError(f"{path}: array '{key}' has {len(out[key])} rows, 'points' has {n}")
        if "counts" in z.files:
            out["counts"] = np.asarray(z["counts"]).astype(np.int64)
            if out["counts"].shape != (n,):
                raise ValueError(f"{path}: array 'counts' must be (N,), has shape {out['counts'].shape}")
    out["points"] = out["points"].astype(np.float32)
    return out


def evaluate_sets(sets: dict[str, dict], methods: tuple[str, ...], model: Path | None, threads: int) -> dict:
    from services.grasp_estimation.estimators import make_estimator

    estimators = {}
    for m in methods:
        base, opts = EVAL_VARIANTS.get(m, (m, {}))
        estimators[m] = make_estimator(base, model_path=model, intra_op_threads=threads, **opts)
    results: dict[str, dict] = {m: {} for m in methods}
    prep: dict[str, dict] = {}
    timing: dict[str, float] = {m: 0.0 for m in methods}
    from tqdm import tqdm

    for name, raw in tqdm(sets.items(), desc="evaluate", unit="set"):
        pts, rows, rejects = preprocess_set(raw["points"], raw.get("counts"), int(raw.get("seed", 0)))
        prep[name] = {"n_clouds": len(raw["points"]), "n_kept": len(rows), "rejected": rejects}
        truth = [np.asarray(raw[k])[rows] for k in ("centre", "radius", "theta", "phi")]
        for m, est in estimators.items():
            t0 = time.perf_counter()
            g = est.estimate(pts)
            timing[m] += time.perf_counter() - t0
            results[m][name] = score_estimate(g, *truth)
    return {"results": results, "preprocess": prep, "method_seconds": timing}


def markdown_table(report: dict) -> str:
    res = report["results"]
    methods = list(res)
    base = [c for c in ("normal", "noise", "outlier", "clutter", "combined") if c in next(iter(res.values()))]
    names = METHOD_NAMES
    lines = [
        f"Measured by `{report['command']}` (n = {report['n_per_condition']} clouds per condition drawn, "
        f"rejected ones not scored; git {report['git_revision']}).",
        "",
    ]
    if base:
        hdr = "| IoU_3D, ours (paper) | " + " | ".join(base) + " |"
        lines += [hdr, "|---" * (len(base) + 1) + "|"]
        for m in methods:
            cells = []
            for c in base:
                ours = res[m][c]["iou3d"]
                paper = PAPER_IOU.get(EVAL_VARIANTS.get(m, (m,))[0], {}).get(c)
                cells.append(f"**{ours:.3f}** ({paper:.2f})" if paper is not None else f"**{ours:.3f}**")
            lines.append(f"| {names.get(m, m)} | " + " | ".join(cells) + " |")
        lines += [
            "",
            "| orientation error (°), ours (paper) | " + " | ".join(base) + " |",
            "|---" * (len(base) + 1) + "|",
        ]
        for m in methods:
            cells = []
            for c in base:
                ours = res[m][c]["orientation_error_deg"]
                paper = PAPER_ORIENTATION_DEG.get(c) if m.startswith("pointnet") else None
                cells.append(f"**{ours:.2f}** ({paper:.1f})" if paper is not None else f"**{ours:.2f}** (-)")
            lines.append(f"| {names.get(m, m)} | " + " | ".join(cells) + " |")
        lines += [
            "",
            "| share IoU_3D ≥ 0.75 / error ≤ 8° | " + " | ".join(base) + " |",
            "|---" * (len(base) + 1) + "|",
        ]
        for m in methods:
            cells = [
                f"{res[m][c]['share_iou_ge_0.75']:.3f} / {res[m][c]['share_error_le_8deg']:.3f}" for c in base
            ]
            lines.append(f"| {names.get(m, m)} | " + " | ".join(cells) + " |")
    sweep = [c for c in next(iter(res.values())) if c.startswith("noise_")]
    if sweep:
        lines += [
            "",
            "| noise sweep, IoU_3D / orientation error (°) | " + " | ".join(sweep) + " |",
            "|---" * (len(sweep) + 1) + "|",
        ]
        for m in methods:
            cells = [f"{res[m][c]['iou3d']:.3f} / {res[m][c]['orientation_error_deg']:.2f}" for c in sweep]
            lines.append(f"| {names.get(m, m)} | " + " | ".join(cells) + " |")
    others = [c for c in next(iter(res.values())) if c not in base and c not in sweep]
    for c in others:
        lines += ["", f"| {c} | IoU_3D | orientation error (°) | n |", "|---|---|---|---|"]
        for m in methods:
            r = res[m][c]
            lines.append(
                f"| {names.get(m, m)} | {r['iou3d']:.3f} | {r['orientation_error_deg']:.2f} | {r['n']} |"
            )
    prep = report.get("preprocess", {})
    if prep:
        lines += [
            "",
            "Pre-processing: "
            + "; ".join(
                f"{k} {v['n_kept']}/{v['n_clouds']} kept" + (f" ({v['rejected']})" if v["rejected"] else "")
                for k, v in prep.items()
            ),
        ]
    return "\n".join(lines) + "\n"


def plot_sweep(report: dict, path: Path) -> bool:
    """Noise sweep: IoU_3D and orientation error vs σ (mm), one line per method, drawn with OpenCV."""
    import cv2

    res = report["results"]
    sweep = [c for c in next(iter(res.values())) if c.startswith("noise_")]
    if not sweep:
        return False
    sig = [float(c[len("noise_") : -2]) for c in sweep]
    W, H, pad = 1000, 460, 60
    img = np.full((H, W, 3), 255, np.uint8)
    colours = {
        "pointnet": (200, 60, 30),
        "pointnet_network": (230, 160, 40),
        "ransac": (30, 140, 30),
        "hough": (30, 30, 200),
    }
    panels = [("IoU_3D", "iou3d", 0.0, 1.0), ("orientation error (deg)", "orientation_error_deg", 0.0, None)]
    pw = (W - 3 * pad) // 2
    xs_log = np.log10(sig)
    for k, (title, key, y0, y1) in enumerate(panels):
        vals = {m: [res[m][c][key] for c in sweep] for m in res}
        if y1 is None:
            y1 = max(10.0, float(np.nanmax([v for vs in vals.values() for v in vs])) * 1.1)
        ox = pad + k * (pw + pad)
        cv2.rectangle(img, (ox, pad), (ox + pw, H - pad), (0, 0, 0), 1)
        cv2.putText(img, title, (ox + 5, pad - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)

        def to_px(x, y, ox=ox, y0=y0, y1=y1):
            fx = (x - xs_log.min()) / max(xs_log.max() - xs_log.min(), 1e-9)
            fy = (y - y0) / (y1 - y0)
            return int(ox + 10 + fx * (pw - 20)), int(H - pad - fy * (H - 2 * pad))

        for s, xl in zip(sig, xs_log):
            px, _ = to_px(xl, y0)
            cv2.putText(img, f"{s:g}", (px - 8, H - pad + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        for f in np.linspace(0, 1, 5):
            yv = y0 + f * (y1 - y0)
            _, py = to_px(xs_log.min(), yv)
            cv2.putText(
                img,
                f"{yv:.2f}" if y1 <= 1 else f"{yv:.0f}",
                (ox - 45, py + 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
            )
        for m, vs in vals.items():
            pts = [to_px(xl, v) for xl, v in zip(xs_log, vs) if np.isfinite(v)]
            for a, b in itertools.pairwise(pts):
                cv2.line(img, a, b, colours.get(m, (0, 0, 0)), 2, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, p, 4, colours.get(m, (0, 0, 0)), -1, cv2.LINE_AA)
    cv2.putText(
        img,
        "noise sigma (mm), log scale",
        (W // 2 - 110, H - 30),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    for i, m in enumerate(res):
        cv2.putText(
            img,
            m,
            (pad + 230 * i, H - 8),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            colours.get(m, (0, 0, 0)),
            2,
            cv2.LINE_AA,
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    return bool(cv2.imwrite(str(path), img))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.grasp_estimation.estimators import GRASP_METHODS

    parser.add_argument("--out", type=Path, required=True, help="results JSON")
    parser.add_argument("--n", type=int, default=300, help="clouds drawn per condition (default 300)")
    parser.add_argument(
        "--seed", type=int, default=EVAL_SEED, help=f"first generator seed (default {EVAL_SEED})"
    )
    parser.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help=f"comma-separated, of {GRASP_METHODS} and {tuple(EVAL_VARIANTS)} (default: all)",
    )
    parser.add_argument(
        "--model", type=Path, default=None, help="PointNet ONNX (default models/pointnet.onnx)"
    )
    parser.add_argument(
        "--sweep-mm",
        default=",".join(f"{s:g}" for s in SWEEP_MM),
        help="noise sweep σ values in mm; '' for none",
    )
    parser.add_argument(
        "--clouds",
        type=Path,
        default=None,
        help="evaluate outside clouds instead (.npz: points, centre, radius, theta, phi[, counts])",
    )
    parser.add_argument("--kinect", action="store_true", help="also run the Azure Kinect foam-sphere check")
    parser.add_argument("--md", type=Path, default=None, help="markdown table (default: --out with .md)")
    parser.add_argument("--plot", type=Path, default=None, help="noise-sweep PNG (default: --out with .png)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")


def _command_line(args: argparse.Namespace) -> str:
    parts = ["pomona eval grasp", f"--out {args.out}"]
    if args.clouds is not None:
        parts.append(f"--clouds {args.clouds}")
    else:
        sweep = args.sweep_mm or "''"
        parts += [f"--n {args.n}", f"--seed {args.seed}", f"--sweep-mm {sweep}"]
    parts.append(f"--methods {args.methods}")
    if args.model is not None:
        parts.append(f"--model {args.model}")
    if args.kinect:
        parts.append("--kinect")
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    from services.runtime.paths import git_revision

    methods = tuple(m for m in args.methods.split(",") if m)
    t0 = time.perf_counter()
    try:
        if args.clouds is not None:
            sets = {args.clouds.stem: {**load_clouds(args.clouds), "seed": args.seed}}
        else:
            sweep = tuple(float(s) for s in args.sweep_mm.split(",") if s.strip())
            sets = make_sets(args.n, args.seed, sweep)
        report = evaluate_sets(sets, methods, args.model, args.threads)
    except ValueError as exc:
        print(f"pomona eval grasp: {exc}", file=sys.stderr)
        return 1
    report.update(
        command=_command_line(args),
        n_per_condition=args.n if args.clouds is None else None,
        seed=args.seed,
        git_revision=git_revision(),
        wall_s=round(time.perf_counter() - t0, 1),
        paper={"iou3d": PAPER_IOU, "orientation_error_deg": {"pointnet": PAPER_ORIENTATION_DEG}},
        thresholds={"iou3d": IOU_THRESHOLD, "orientation_error_deg": ORIENTATION_THRESHOLD_DEG},
    )
    if any(m.startswith("pointnet") for m in methods):
        from services.runtime.onnx_meta import read_metadata
        from services.runtime.paths import models_dir

        mp = args.model or models_dir() / "pointnet.onnx"
        meta = read_metadata(mp)
        report["model"] = {
            "path": str(mp),
            "git_revision": meta.get("git_revision"),
            "scale_m": meta.get("scale_m"),
        }
    if args.kinect:
        from services.offline.grasp.kinect_check import kinect_check

        report["kinect"] = kinect_check(model_path=args.model)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    md = markdown_table(report)
    if "kinect" in report:
        from services.offline.grasp.kinect_check import kinect_markdown

        md += "\n" + kinect_markdown(report["kinect"])
    md_path = args.md or args.out.with_suffix(".md")
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(md)
    plot_path = args.plot or args.out.with_suffix(".png")
    plotted = plot_sweep(report, plot_path)
    print(md)
    print(
        f"wrote {args.out}, {md_path}" + (f", {plot_path}" if plotted else "") + f" in {report['wall_s']} s"
    )
    return 0
