"""The sphere-fitting baselines: RANSAC (least-squares sphere on the inliers) and a Hough transform over
centres and radii. The approach angles come from the fitted centre and the visible centre."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.grasp_estimation.estimate import (
    GraspEstimate,
    angles_from_centres,
    check_points,
    make_grasp_estimate,
)

# ---------------------------------------------------------------------------------------------- RANSAC


@dataclass(frozen=True)
class RansacConfig:
    min_radius_m: float = 0.02  # hypotheses outside the radius bounds are discarded
    max_radius_m: float = 0.07
    inlier_threshold_m: float = 0.004  # | |p - c| - r | below this: inlier
    iterations: int = 300
    centre_behind: bool = True  # the camera sees the convex side: centre farther (z) than the cloud mean
    seed: int = 0


def fit_sphere_lsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares sphere through (M >= 4, 3) points: (centre (3,), radius). Float64."""
    p = np.asarray(points, np.float64)
    A = np.concatenate([2.0 * p, np.ones((len(p), 1))], axis=1)
    b = np.sum(p * p, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    return c, float(np.sqrt(max(r2, 0.0)))


def ransac_sphere(
    pts: np.ndarray, cfg: RansacConfig, rng: np.random.Generator
) -> tuple[np.ndarray, float, bool]:
    """One cloud (P, 3) metres -> (centre (3,), radius, ok). 4-point hypotheses, LSQ refit on inliers."""
    mean = pts.mean(axis=0).astype(np.float64)
    p = pts.astype(np.float64) - mean  # centred for conditioning
    P = len(p)
    idx = np.stack([rng.choice(P, 4, replace=False) for _ in range(cfg.iterations)])
    s = p[idx]  # (K, 4, 3)
    A = np.concatenate([2.0 * s, np.ones((cfg.iterations, 4, 1))], axis=2)
    b = np.sum(s * s, axis=2)
    det = np.linalg.det(A)
    good = np.abs(det) > 1e-12
    if not good.any():
        return mean, float("nan"), False
    sol = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    c = sol[:, :3]
    r = np.sqrt(np.maximum(sol[:, 3] + np.sum(c * c, axis=1), 0.0))
    ok = (r >= cfg.min_radius_m) & (r <= cfg.max_radius_m)
    if cfg.centre_behind:
        ok &= c[:, 2] > 0.0
    if not ok.any():
        return mean, float("nan"), False
    c, r = c[ok], r[ok]
    resid = np.abs(np.linalg.norm(p[None, :, :] - c[:, None, :], axis=2) - r[:, None])
    counts = (resid < cfg.inlier_threshold_m).sum(axis=1)
    best = int(np.argmax(counts))
    inliers = resid[best] < cfg.inlier_threshold_m
    centre, radius = c[best], float(r[best])
    if inliers.sum() >= 4:
        c2, r2 = fit_sphere_lsq(p[inliers])
        if cfg.min_radius_m <= r2 <= cfg.max_radius_m and (not cfg.centre_behind or c2[2] > 0.0):
            centre, radius = c2, r2
    return centre + mean, radius, True


def input_rng(seed: int, points: np.ndarray) -> np.random.Generator:
    """The random draws of one call, seeded by its input: an estimator is a function of the clouds it is
    given, whatever came before (frames a loaded worker dropped, another worker's share), so a replayed
    frame is fitted exactly as it was live."""
    import zlib

    return np.random.default_rng([seed, zlib.crc32(np.ascontiguousarray(points).tobytes())])


class RansacEstimator:
    method = "ransac"

    def __init__(self, cfg: RansacConfig = RansacConfig()):
        self.cfg = cfg

    def estimate(self, points: np.ndarray) -> GraspEstimate:
        rng = input_rng(self.cfg.seed, points)
        return _fit_each(points, lambda p: ransac_sphere(p, self.cfg, rng), self.method, self.cfg)


# ----------------------------------------------------------------------------------------------- Hough


@dataclass(frozen=True)
class HoughConfig:
    min_radius_m: float = 0.02
    max_radius_m: float = 0.07
    coarse_cell_m: float = 0.005  # centre grid and radius bin of the first vote
    lateral_half_m: float = 0.05  # centre grid spans the cloud mean ± this in x and y
    fine_cell_m: float = 0.001  # second vote, around the coarse peak
    fine_half_cells: int = 4  # the fine grid spans ± this many fine cells (per axis) around the peak
    front_margin_m: float = 0.01  # how far in front of the cloud mean (z) a centre may lie


def _hough_vote(
    p: np.ndarray, centres: np.ndarray, r_lo: float, r_bin: float, n_r: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each point votes for every (centre, radius bin) at its distance. -> (votes (C, n_r), dist (C, P))."""
    d2 = np.sum(centres * centres, axis=1)[:, None] + np.sum(p * p, axis=1)[None, :] - 2.0 * centres @ p.T
    dist = np.sqrt(np.maximum(d2, 0.0))
    rbin = np.floor((dist - r_lo) / r_bin).astype(np.int64)
    inside = (rbin >= 0) & (rbin < n_r)
    flat = (np.arange(len(centres))[:, None] * n_r + rbin)[inside]
    votes = np.bincount(flat, minlength=len(centres) * n_r).reshape(len(centres), n_r)
    return votes, dist


def hough_sphere(pts: np.ndarray, cfg: HoughConfig) -> tuple[np.ndarray, float, bool]:
    """One cloud (P, 3) metres -> (centre (3,), radius, ok): coarse then fine 4D (c, r) accumulator."""
    mean = pts.mean(axis=0).astype(np.float64)
    p = (pts.astype(np.float64) - mean).astype(np.float32)  # float32 halves the vote's memory traffic
    h = cfg.coarse_cell_m
    xy = np.arange(-cfg.lateral_half_m, cfg.lateral_half_m + 1e-9, h)
    z = np.arange(-cfg.front_margin_m, cfg.max_radius_m + 1e-9, h)
    gx, gy, gz = np.meshgrid(xy, xy, z, indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1).astype(np.float32)
    n_r = int(np.ceil((cfg.max_radius_m - cfg.min_radius_m) / h))
    votes, _ = _hough_vote(p, centres, cfg.min_radius_m, h, n_r)
    if votes.max() == 0:
        return mean, float("nan"), False
    ci, ri = np.unravel_index(int(np.argmax(votes)), votes.shape)
    c0, r0 = centres[ci], cfg.min_radius_m + (ri + 0.5) * h
    # Fine vote around the coarse peak.
    f = cfg.fine_cell_m
    off = np.arange(-cfg.fine_half_cells, cfg.fine_half_cells + 1) * f
    fx, fy, fz = np.meshgrid(off, off, off, indexing="ij")
    fine = (c0 + np.stack([fx.ravel(), fy.ravel(), fz.ravel()], axis=1)).astype(np.float32)
    r_lo = max(cfg.min_radius_m, r0 - 2 * h)
    n_rf = int(np.ceil((min(cfg.max_radius_m, r0 + 2 * h) - r_lo) / f))
    votes_f, _ = _hough_vote(p, fine, r_lo, f, max(n_rf, 1))
    cj, rj = np.unravel_index(int(np.argmax(votes_f)), votes_f.shape)
    return fine[cj].astype(np.float64) + mean, float(r_lo + (rj + 0.5) * f), True


class HoughEstimator:
    method = "hough"

    def __init__(self, cfg: HoughConfig = HoughConfig()):
        self.cfg = cfg

    def estimate(self, points: np.ndarray) -> GraspEstimate:
        return _fit_each(points, lambda p: hough_sphere(p, self.cfg), self.method, self.cfg)


def _fit_each(points: np.ndarray, fit, method: str, cfg) -> GraspEstimate:
    pts = check_points(points)
    n = len(pts)
    centre = np.zeros((n, 3))
    radius = np.zeros(n)
    failed = np.zeros(n, bool)
    position = pts.mean(axis=1).astype(np.float64) if n else np.zeros((0, 3))
    for i in range(n):
        c, r, ok = fit(pts[i])
        centre[i], radius[i], failed[i] = c, r, not ok
    theta, phi = angles_from_centres(position, centre)
    return make_grasp_estimate(
        centre, radius, position, theta, phi, method, cfg.min_radius_m, cfg.max_radius_m, failed
    )
