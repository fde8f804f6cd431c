"""``pomona eval sizing``: how big the pipeline thinks each apple is, against the synthetic orchard's truth.

Each rendered frame (colour + the sensor-modelled depth) goes through what the services run: Dasnet at the
recognition service's scale policy, its masks back-projected and pre-processed as cloud processing does
(``points_from_mask`` + ``preprocess_fruit``), and the grasp stage's estimator with its support check
(``estimator_from_config``). A detection is matched to the true apple it boxes (box IoU >= 0.5) and its
radius compared with the true sphere's. Errors are reported per visibility band of the true apple.

``--mask`` chooses what is back-projected, to tell mask error from fit error: ``model`` (the service),
``ellipse`` (the ellipse inscribed in the detected box) or ``true`` (the apple's true visible pixels, an
oracle). ``--erode-px`` erodes that mask before back-projection (default: cloud processing's ``mask_erode_px``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

VIS_BANDS = ((0.0, 0.4), (0.4, 0.7), (0.7, 1.01))
MASKS = ("model", "ellipse", "true")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=60, help="synthetic frames (default 60)")
    p.add_argument("--seed", type=int, default=300000, help="first scene seed (default 300000)")
    p.add_argument("--mask", choices=MASKS, default="model", help="what is back-projected (default model)")
    p.add_argument(
        "--erode-px",
        type=int,
        default=0,
        help="erode the mask by this many px first (default 0, as the service)",
    )
    p.add_argument("--model", type=Path, default=None, help="Dasnet ONNX (default models/dasnet_int8.onnx)")
    p.add_argument("--method", default="pointnet", help="grasp method (default pointnet, the service's)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    p.add_argument("--out", type=Path, default=None, help="results JSON")


def band_stats(err_mm: np.ndarray, vis: np.ndarray) -> dict[str, dict]:
    """Signed radius errors (mm) -> per visibility band: n, median |error|, bias (median signed error)."""
    out = {}
    for lo, hi in (*VIS_BANDS, (0.0, 1.01)):
        sel = (vis >= lo) & (vis < hi)
        key = "all" if (lo, hi) == (0.0, 1.01) else f"{lo:.1f}-{min(hi, 1.0):.1f}"
        e = err_mm[sel]
        out[key] = {
            "n": int(sel.sum()),
            "median_abs_mm": float(np.median(np.abs(e))) if e.size else None,
            "bias_median_mm": float(np.median(e)) if e.size else None,
            "bias_mean_mm": float(np.mean(e)) if e.size else None,
        }
    return out


def mask_for(kind: str, res, k: int, frame, apple_index: int, shape) -> np.ndarray:
    """The full-frame bool mask of detection ``k`` of ``res`` for ``--mask kind``."""
    from services.offline.recognition.scoring import box_ellipse

    H, W = shape
    if kind == "true":
        return frame.instance_ids == apple_index + 1
    bm = res.masks[k]
    if kind == "model":
        return bm.to_full(H, W)
    full = np.zeros((H, W), bool)
    full[bm.y0 : bm.y0 + bm.height, bm.x0 : bm.x0 + bm.width] = box_ellipse(
        res.boxes_xyxy[k], bm.y0, bm.x0, bm.height, bm.width
    )
    return full


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.cloud_processing.config import CloudProcessingConfig
    from services.cloud_processing.preprocess import (
        PreprocessConfig,
        erode_mask,
        points_from_mask,
        preprocess_fruit,
    )
    from services.grasp_estimation.config import GraspEstimationConfig
    from services.grasp_estimation.estimators import estimator_from_config
    from services.offline.recognition.scoring import box_iou
    from services.orchard_sim import SceneConfig, render_frame
    from services.recognition.config import RecognitionConfig
    from services.recognition.model import DasnetModel, default_model_path
    from services.runtime.config import load_config
    from services.runtime.onnx_meta import pointnet_n_points

    dasnet = DasnetModel.load(args.model or default_model_path(), intra_op_threads=args.threads)
    policy = load_config(RecognitionConfig).scale
    erode = args.erode_px if args.erode_px is not None else load_config(CloudProcessingConfig).mask_erode_px
    est = estimator_from_config(GraspEstimationConfig(method=args.method))
    pre = PreprocessConfig(n_points=getattr(est, "n_points", None) or pointnet_n_points())
    rng = np.random.default_rng(0)
    errs, vis, rejected, missed = [], [], 0, 0
    for seed in tqdm(range(args.seed, args.seed + args.frames), desc="eval sizing", unit="frame"):
        f = render_frame(SceneConfig(), seed)
        cam = f.camera
        res, _ = dasnet.detect_scaled(f.color, policy, f.depth_mm, 0.001, cam.fx)
        keep = res.scores >= dasnet.score_threshold
        gt = np.asarray([a.box_xyxy for a in f.apples], np.float64).reshape(-1, 4)
        if not len(gt):
            continue
        iou = box_iou(res.boxes_xyxy[keep].astype(np.float64), gt) if keep.any() else np.zeros((0, len(gt)))
        used = set()
        for k in np.argsort(-res.scores[keep]):
            j = int(np.argmax(iou[k])) if iou.shape[1] else -1
            if j < 0 or iou[k, j] < 0.5 or j in used:
                continue
            used.add(j)
            kk = int(np.flatnonzero(keep)[k])
            mask = erode_mask(mask_for(args.mask, res, kk, f, j, f.depth_mm.shape), erode)
            pts = points_from_mask(mask, f.depth_mm, cam.fx, cam.fy, cam.cx, cam.cy)
            pr = preprocess_fruit(pts, pre, rng)
            if pr.points is None:
                rejected += 1
                continue
            g = est.estimate(pr.points[None])
            errs.append((float(g.radius_m[0]) - f.apples[j].radius_m) * 1000.0)
            vis.append(f.apples[j].visible_fraction)
        missed += len(gt) - len(used)
    err, v = np.asarray(errs), np.asarray(vis)
    report = {
        "frames": args.frames,
        "first_seed": args.seed,
        "mask": args.mask,
        "erode_px": erode,
        "model": str(dasnet.path),
        "method": args.method,
        "sized": int(err.size),
        "rejected_by_preprocess": rejected,
        "true_apples_not_matched": missed,
        "by_visibility": band_stats(err, v),
    }
    print(f"\nradius error (estimate - truth), {report['sized']} apples, mask {args.mask}, erode {erode} px")
    print(f"{'visible':<10}{'n':>6}{'median |e| mm':>15}{'bias (median) mm':>18}{'bias (mean) mm':>16}")
    for key, s in report["by_visibility"].items():
        if s["n"]:
            print(
                f"{key:<10}{s['n']:>6}{s['median_abs_mm']:>15.2f}{s['bias_median_mm']:>18.2f}"
                f"{s['bias_mean_mm']:>16.2f}"
            )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))
