"""Issue 5 item 6: sphere fits on a real sensor, the two Azure Kinect frames of white foam spheres.

``pomona eval grasp --kinect --out FILE.json`` (or ``kinect_check()`` from Python) segments each sphere in
``<data_dir>/rgbd/kinect-spheres/frame{0,1}_{color,depth}.png`` (bright, unsaturated pixels with a depth
reading in front of the back wall, connected components, each trimmed to a depth band around its median),
back-projects it with ``points_from_mask``, runs ``preprocess_fruit`` and fits it with every method. The
source gives no intrinsics: we assume the Azure Kinect's nominal 1080p colour camera (fx = fy = 913 px,
principal point at the image centre), so absolute radii carry that assumption's scale error; what the
check measures is consistency between the two frames and the fit residual on real noise.
Spheres are matched across frames by the order of their image centroids (left to right).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class KinectCheckConfig:
    fx: float = 913.0  # assumed (nominal Azure Kinect 1920x1080 colour camera); not given by the source
    fy: float = 913.0
    cx: float = 959.5
    cy: float = 539.5
    min_value: int = 160  # HSV V: the lit foam (the doors behind are as bright but beyond max_depth_m)
    max_saturation: int = 40
    max_depth_m: float = 1.6  # the wall behind is at ~1.67 m
    min_area_px: int = 500
    depth_band_m: float = 0.12  # keep component pixels within this of the component's median depth
    min_radius_m: float = 0.015  # bounds for RANSAC / Hough (the spheres are not apples: wider than default)
    max_radius_m: float = 0.15
    seed: int = 0


def segment_spheres(rgb: np.ndarray, depth_mm: np.ndarray, cfg: KinectCheckConfig) -> list[np.ndarray]:
    """RGB uint8 (H, W, 3) + depth uint16 mm (H, W) -> one bool mask (H, W) per sphere, left to right."""
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    z = depth_mm.astype(np.float32) / 1000.0
    cand = (
        (hsv[..., 2] >= cfg.min_value) & (hsv[..., 1] <= cfg.max_saturation) & (z > 0) & (z < cfg.max_depth_m)
    )
    cand = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels, stats, cents = cv2.connectedComponentsWithStats(cand, connectivity=8)
    masks = []
    for k in range(1, n):
        w, h, area = stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT], stats[k, cv2.CC_STAT_AREA]
        # A sphere (or its lit cap) is a compact blob; strips along door edges are not.
        x0, y0 = stats[k, cv2.CC_STAT_LEFT], stats[k, cv2.CC_STAT_TOP]
        on_border = x0 == 0 or y0 == 0 or x0 + w >= cand.shape[1] or y0 + h >= cand.shape[0]
        if on_border or area < cfg.min_area_px or not (0.3 <= h / w <= 3.0) or area < 0.45 * w * h:
            continue
        m = labels == k
        med = float(np.median(z[m]))
        m &= np.abs(z - med) < cfg.depth_band_m
        masks.append((cents[k][0], m))
    return [m for _, m in sorted(masks, key=lambda t: t[0])]


RIM_RINGS_PX = ((0, 1), (1, 2), (2, 3), (3, 4))
RIM_INNER_ERODE_PX = 4


def rim_residuals(mask: np.ndarray, depth_mm: np.ndarray, cfg: KinectCheckConfig) -> dict | None:
    """Where a mask's rim lies against the sphere fitted to its interior: a least-squares sphere on the mask
    eroded by ``RIM_INNER_ERODE_PX``, then per ring of the rim (px from the mask's edge) the median distance
    of its points outside that sphere (mm; positive = behind the surface, as a sensor's mixed pixels at a
    depth edge are). None when the interior is too small to fit."""
    from services.cloud_processing.preprocess import erode_mask, points_from_mask
    from services.grasp_estimation.spheres import fit_sphere_lsq

    inner = erode_mask(mask, RIM_INNER_ERODE_PX)
    if inner.sum() < 200:
        return None
    pts = points_from_mask(inner, depth_mm, cfg.fx, cfg.fy, cfg.cx, cfg.cy).astype(np.float64)
    centre, radius = fit_sphere_lsq(pts)
    out = {"inner_radius_m": float(radius)}
    for lo, hi in RIM_RINGS_PX:
        ring = erode_mask(mask, lo) & ~erode_mask(mask, hi)
        p = points_from_mask(ring, depth_mm, cfg.fx, cfg.fy, cfg.cx, cfg.cy).astype(np.float64)
        d = (np.linalg.norm(p - centre, axis=1) - radius) * 1000.0
        out[f"ring_{lo}_{hi}px_median_mm"] = float(np.median(d)) if d.size else None
    return out


def _residual_rms_mm(points: np.ndarray, centre: np.ndarray, radius: float) -> float:
    return float(np.sqrt(np.mean((np.linalg.norm(points - centre, axis=1) - radius) ** 2)) * 1000.0)


def kinect_check(
    data_dir: Path | None = None, model_path: Path | None = None, cfg: KinectCheckConfig = KinectCheckConfig()
) -> dict:
    """-> {"config", "frames": [{"n_spheres"}], "spheres": [{"radius_m": {method: [f0, f1]}, ...}]}.

    Raises FileNotFoundError naming the folder when the frames are absent.
    """
    import cv2

    from services.cloud_processing.preprocess import PreprocessConfig, points_from_mask, preprocess_fruit
    from services.grasp_estimation.estimators import GRASP_METHODS, make_estimator
    from services.runtime.paths import data_dir as default_data_dir

    folder = Path(data_dir or default_data_dir()) / "rgbd" / "kinect-spheres"
    bounds = {"min_radius_m": cfg.min_radius_m, "max_radius_m": cfg.max_radius_m}
    ests = {
        "pointnet": make_estimator("pointnet", model_path=model_path),
        "ransac": make_estimator("ransac", inlier_threshold_m=0.005, **bounds),
        "hough": make_estimator("hough", coarse_cell_m=0.005, lateral_half_m=0.1, **bounds),
    }
    rng = np.random.default_rng(cfg.seed)
    per_frame = []
    for i in (0, 1):
        cpath, dpath = folder / f"frame{i}_color.png", folder / f"frame{i}_depth.png"
        if not cpath.is_file() or not dpath.is_file():
            raise FileNotFoundError(f"{folder}: frame{i}_color.png / frame{i}_depth.png not found")
        bgr = cv2.imread(str(cpath), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
        if bgr is None or depth is None or depth.dtype != np.uint16:
            raise ValueError(f"{folder}: frame{i} is unreadable or its depth is not uint16 millimetres")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        spheres = []
        for m in segment_spheres(rgb, depth, cfg):
            raw = points_from_mask(m, depth, cfg.fx, cfg.fy, cfg.cx, cfg.cy)
            res = preprocess_fruit(raw, PreprocessConfig(max_depth_m=cfg.max_depth_m), rng)
            v, u = np.nonzero(m)
            entry = {
                "centroid_px": [float(u.mean()), float(v.mean())],
                "n_raw": res.n_raw,
                "n_voxel": res.n_voxel,
            }
            entry["reject_reason"] = res.reject_reason
            entry["rim"] = rim_residuals(m, depth, cfg)
            if res.points is not None:
                for name in GRASP_METHODS:
                    g = ests[name].estimate(res.points[None])
                    entry[name] = {
                        "radius_m": float(g.radius_m[0]),
                        "centre_m": [float(x) for x in g.centre_m[0]],
                        "residual_rms_mm": _residual_rms_mm(res.points, g.centre_m[0], float(g.radius_m[0])),
                        "valid": bool(g.valid[0]),
                        "reason": g.reason[0],
                    }
            spheres.append(entry)
        per_frame.append(spheres)
    n = min(len(f) for f in per_frame)
    out = []
    for k in range(n):
        a, b = per_frame[0][k], per_frame[1][k]
        row = {
            "sphere": k,
            "centroid_px": [a["centroid_px"], b["centroid_px"]],
            "n_voxel": [a["n_voxel"], b["n_voxel"]],
        }
        for name in GRASP_METHODS:
            if name in a and name in b:
                ra, rb = a[name]["radius_m"], b[name]["radius_m"]
                row[name] = {
                    "radius_m": [ra, rb],
                    "radius_diff_mm": abs(ra - rb) * 1000.0,
                    "residual_rms_mm": [a[name]["residual_rms_mm"], b[name]["residual_rms_mm"]],
                    "valid": [a[name]["valid"], b[name]["valid"]],
                }
        out.append(row)
    return {
        "config": asdict(cfg),
        "folder": str(folder),
        "frames": [{"n_spheres": len(f), "spheres": f} for f in per_frame],
        "spheres": out,
    }


def kinect_markdown(rep: dict) -> str:
    lines = [
        "Azure Kinect foam spheres (real sensor; intrinsics assumed fx = fy = "
        f"{rep['config']['fx']:g} px): radius in frame 0 / frame 1 (mm), |difference|, fit RMS residual (mm).",
        "",
        "| sphere (centroid px) | points (voxels) | PointNet | RANSAC | Hough |",
        "|---|---|---|---|---|",
    ]
    for s in rep["spheres"]:
        cells = []
        for name in ("pointnet", "ransac", "hough"):
            if name not in s:
                cells.append("-")
                continue
            r = s[name]
            flag = "" if all(r["valid"]) else " (filtered)"
            cells.append(
                f"{r['radius_m'][0] * 1000:.1f} / {r['radius_m'][1] * 1000:.1f}, Δ {r['radius_diff_mm']:.1f}, "
                f"rms {r['residual_rms_mm'][0]:.1f}{flag}"
            )
        u, v = s["centroid_px"][0]
        lines.append(
            f"| {s['sphere']} ({u:.0f}, {v:.0f}) | {s['n_voxel'][0]} / {s['n_voxel'][1]} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines) + "\n"
