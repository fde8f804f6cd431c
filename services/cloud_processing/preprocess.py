"""The one pre-processing of a fruit's point cloud, as the paper describes it.

mask + aligned depth + intrinsics -> points (``points_from_mask``), then ``preprocess_fruit``:
drop non-finite and out-of-range points, Euclidean outlier rejection (distance to the cloud centre
> ``outlier_factor`` x the mean distance, ``outlier_passes`` times), voxel downsampling on open3d's grid
(``voxel_size_m``; every fruit of a frame in one pass: ``grouped.py``), rejection of clouds with fewer than ``min_points`` voxels, and ``n_points`` picked
at random without replacement (seeded through the caller's ``np.random.Generator``).

All points are float32 metres in the camera optical frame O (x right, y down, z forward).
Used as is by the cloud-processing service, the PointNet training pool and ``pomona eval grasp``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from proto.v1.messages import DISTORTION_MODELS
from services.cloud_processing.grouped import (
    group_means,
    pick_grouped,
    reject_outliers_grouped,
    voxel_downsample_grouped,
)

REJECT_REASONS = ("too_few_points", "no_depth", "non_finite")


@dataclass(frozen=True)
class PreprocessConfig:
    outlier_factor: float = 2.0  # reject points farther than this x the mean distance to the centre
    outlier_passes: int = 3
    voxel_size_m: float = 0.003
    n_points: int = 200  # points handed to the grasp estimator
    min_points: int = 200  # fewer voxels than this after downsampling: rejected
    min_depth_m: float = 0.1
    max_depth_m: float = 3.0
    mask_erode_px: int = 0  # erode the mask by this many px before back-projection (erode_mask)

    def __post_init__(self) -> None:
        if self.n_points > self.min_points:
            raise ValueError(
                f"PreprocessConfig: n_points ({self.n_points}) must not exceed min_points ({self.min_points})"
            )
        if self.voxel_size_m < 0 or self.outlier_factor <= 0 or self.outlier_passes < 0:
            raise ValueError("PreprocessConfig: voxel_size_m >= 0, outlier_factor > 0, outlier_passes >= 0")


@dataclass
class PreprocessResult:
    """``points`` (n_points, 3) float32 metres in O, or None when rejected (then ``reject_reason`` says why).

    ``centre`` (3,) float32: mean of the returned points (the visible-part centre the network input is
    expressed relative to); of whatever survived when rejected, NaN when nothing did.
    ``n_raw`` input points, ``n_filtered`` after finite/depth checks and outlier rejection, ``n_voxel``
    after voxel downsampling.
    """

    points: np.ndarray | None
    centre: np.ndarray
    n_raw: int
    n_filtered: int
    n_voxel: int
    reject_reason: str | None = None


def undistorted_normalised(
    u: np.ndarray,
    v: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    distortion: np.ndarray,
    distortion_model: str = "plumb_bob",
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M,) of a distorted image -> the ideal pinhole's normalised coordinates (x/z, y/z), (M,) each.

    ``plumb_bob`` / ``brown_conrady`` / ``rational_polynomial``: OpenCV's model, inverted by
    ``cv2.undistortPoints`` (up to 14 coefficients). ``inverse_brown_conrady`` (RealSense colour): the
    coefficients map distorted to undistorted coordinates directly, as librealsense deprojects.
    """
    k = np.asarray(distortion, np.float64)
    xd = (np.asarray(u, np.float64) - cx) / fx
    yd = (np.asarray(v, np.float64) - cy) / fy
    if distortion_model == "inverse_brown_conrady":
        k = np.pad(k, (0, max(0, 5 - len(k))))
        r2 = xd * xd + yd * yd
        f = 1 + k[0] * r2 + k[1] * r2 * r2 + k[4] * r2 * r2 * r2
        x, y = xd * f, yd * f
        return x + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x), y + 2 * k[3] * x * y + k[2] * (r2 + 2 * y * y)
    if distortion_model not in DISTORTION_MODELS:
        raise ValueError(f"distortion_model {distortion_model!r} is not one of {DISTORTION_MODELS}")
    import cv2  # only for frames whose lens is distorted

    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    pix = np.stack([np.asarray(u, np.float64), np.asarray(v, np.float64)], axis=1).reshape(-1, 1, 2)
    # Iterated to convergence: the default 5 iterations leave ~0.04 px at the corners of a strong lens.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    norm = cv2.undistortPoints(pix, K, k, None, None, None, criteria).reshape(-1, 2)
    return norm[:, 0], norm[:, 1]


def erode_mask(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask`` (H, W) bool eroded by ``px`` pixels (a disc); 0 = unchanged. A mask's rim is where it spills
    onto the neighbour or the background and where a real sensor's depth mixes the two (flying pixels)."""
    if px <= 0:
        return np.asarray(mask, bool)
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.erode(np.asarray(mask, np.uint8), k).astype(bool)


def points_from_mask(
    mask: np.ndarray,
    depth_mm: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    distortion: np.ndarray | None = None,
    distortion_model: str = "plumb_bob",
) -> np.ndarray:
    """Back-project the masked, valid depth pixels. mask (H, W) bool, depth_mm (H, W) uint16 (0 = no reading).

    Returns (M, 3) float32 metres in the optical frame: x = (u - cx) z / fx, y = (v - cy) z / fy for an
    ideal lens; with non-zero ``distortion`` (OpenCV order k1, k2, p1, p2, k3, ...) the pixels are
    undistorted first (:func:`undistorted_normalised`), so x = x_n z, y = y_n z.
    """
    mask = np.asarray(mask)
    depth_mm = np.asarray(depth_mm)
    if mask.shape != depth_mm.shape[:2] or depth_mm.ndim != 2:
        raise ValueError(f"points_from_mask: mask {mask.shape} and depth {depth_mm.shape} must share (H, W)")
    sel = mask.astype(bool) & (depth_mm > 0)
    v, u = np.nonzero(sel)
    z = depth_mm[v, u].astype(np.float32) * np.float32(0.001)
    if distortion is not None and np.any(np.asarray(distortion) != 0):
        xn, yn = undistorted_normalised(u, v, fx, fy, cx, cy, distortion, distortion_model)
        return np.stack([xn * z, yn * z, z], axis=1).astype(np.float32)
    x = (u.astype(np.float32) - np.float32(cx)) * z / np.float32(fx)
    y = (v.astype(np.float32) - np.float32(cy)) * z / np.float32(fy)
    return np.stack([x, y, z], axis=1).astype(np.float32, copy=False)


def reject_outliers(points: np.ndarray, factor: float, passes: int) -> np.ndarray:
    """Keep points within ``factor`` x the mean distance to the centroid, ``passes`` times. (M, 3)->(K, 3)"""
    pts = np.asarray(points).reshape(-1, 3)
    return pts[reject_outliers_grouped(pts, np.zeros(len(pts), np.int64), 1, factor, passes)]


def voxel_downsample(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Open3D voxel downsampling (the mean of the points in each voxel). (M, 3) float -> (K, 3) float32.
    One call for a whole cloud (the obstacle points of a frame); fruit go through ``preprocess_groups``."""
    if voxel_size_m <= 0 or len(points) == 0:
        return points.astype(np.float32, copy=False)
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    return np.asarray(pcd.voxel_down_sample(voxel_size_m).points, dtype=np.float32)


def preprocess_groups(
    points: np.ndarray,
    labels: np.ndarray,
    n_groups: int,
    cfg: PreprocessConfig,
    rng: np.random.Generator | None,
) -> list[PreprocessResult]:
    """The raw clouds of ``n_groups`` fruit at once: ``points`` (M, 3) float32 metres in O, ``labels`` (M,)
    the fruit of each (0..n_groups-1) -> one PreprocessResult per fruit. With ``rng`` each kept cloud is
    ``n_points`` of its voxels at random (``preprocess_fruit``); without, the whole voxel cloud
    (``filter_and_downsample``)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    lab = np.asarray(labels, np.int64).reshape(-1)
    n_raw = np.bincount(lab, minlength=n_groups)
    finite = np.isfinite(pts).all(axis=1)
    n_finite = np.bincount(lab[finite], minlength=n_groups)
    ok = finite.copy()
    ok[finite] = (pts[finite, 2] >= cfg.min_depth_m) & (pts[finite, 2] <= cfg.max_depth_m)
    pts, lab = pts[ok], lab[ok]
    n_in_range = np.bincount(lab, minlength=n_groups)
    keep = reject_outliers_grouped(pts, lab, n_groups, cfg.outlier_factor, cfg.outlier_passes)
    pts, lab = pts[keep], lab[keep]
    n_filtered = np.bincount(lab, minlength=n_groups)
    vox, vox_lab = voxel_downsample_grouped(pts, lab, n_groups, cfg.voxel_size_m)
    n_voxel = np.bincount(vox_lab, minlength=n_groups)
    centres, _ = group_means(vox, vox_lab, n_groups)
    picked: dict[int, np.ndarray] = {}
    if rng is not None:
        idx, served = pick_grouped(vox_lab, n_groups, cfg.n_points, rng)
        for g, rows in zip(served, idx.reshape(len(served), cfg.n_points)):
            picked[int(g)] = vox[rows]
    starts = np.r_[0, np.cumsum(n_voxel)]
    nan3 = np.full(3, np.nan, np.float32)
    out = []
    for g in range(n_groups):
        if n_raw[g] == 0 or (n_finite[g] and not n_in_range[g]):
            out.append(PreprocessResult(None, nan3, int(n_raw[g]), 0, 0, "no_depth"))
            continue
        if not n_finite[g]:
            out.append(PreprocessResult(None, nan3, int(n_raw[g]), 0, 0, "non_finite"))
            continue
        centre = centres[g].astype(np.float32) if n_voxel[g] else nan3
        counts = (int(n_raw[g]), int(n_filtered[g]), int(n_voxel[g]))
        if n_voxel[g] < cfg.min_points:
            out.append(PreprocessResult(None, centre, *counts, "too_few_points"))
        elif rng is None:
            out.append(PreprocessResult(vox[starts[g] : starts[g + 1]], centre, *counts, None))
        else:
            sample = np.ascontiguousarray(picked[g], dtype=np.float32)
            out.append(PreprocessResult(sample, sample.mean(axis=0).astype(np.float32), *counts, None))
    return out


def filter_and_downsample(points: np.ndarray, cfg: PreprocessConfig) -> PreprocessResult:
    """Every step but the final random pick: ``.points`` is the whole voxel cloud (n_voxel, 3), or None.

    ``preprocess_fruit`` is this plus the pick; the PointNet training pool keeps the whole voxel cloud so
    that each epoch can draw fresh 200-point subsets the same way the runtime does.
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return preprocess_groups(pts, np.zeros(len(pts), np.int64), 1, cfg, None)[0]


def preprocess_fruit(points: np.ndarray, cfg: PreprocessConfig, rng: np.random.Generator) -> PreprocessResult:
    """One fruit's raw cloud (M, 3) float32 metres in O -> PreprocessResult (see its docstring)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return preprocess_groups(pts, np.zeros(len(pts), np.int64), 1, cfg, rng)[0]
