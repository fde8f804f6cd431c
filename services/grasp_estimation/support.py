"""The support check: the sphere a fruit's cloud supports best, and the grasp position on it, for every fruit
of a frame in one batch of numpy calls (no loop over fruit).

On a tree, half the masks spill onto a touching neighbour or a leaf: the cloud then holds two or more
surfaces, its mean lies between them, and a whole-cloud fit (the network's, an LSQ or 4-point RANSAC with
uniform samples) lands between the fruits. A locally sampled RANSAC (the 3 other points of each hypothesis
drawn among the first's ``neighbours`` nearest: the points of one fruit) finds the dominant fruit's
sphere; the estimator's sphere is kept when it has as many inliers.

Every array below carries the fruit on its first axis: clouds (N, P, 3), hypotheses (N, K, ...),
residuals (N, K, P). A frame of 50 apples is a few (50, 300, 200) passes, not 50 Python fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.grasp_estimation.estimate import GraspEstimate, angles_from_centres
from services.grasp_estimation.spheres import input_rng
from services.runtime import geometry

SCORE_POINTS = 50  # points every hypothesis is first counted on
FINALISTS = 8  # hypotheses then counted on every point


@dataclass(frozen=True)
class SupportConfig:
    """The sphere a cloud supports best, and the grasp position on it (``support_check``)."""

    enabled: bool = True
    inlier_m: float = 0.003  # | |p - c| - r | below this: on the sphere (the sensor's noise is ~1 mm at 1 m)
    # Noisy depth widens it: at most this, from the robust residual scale of the best sphere's points.
    max_inlier_m: float = 0.008
    neighbours: int = 40  # the other 3 points of a hypothesis: among the first's this many nearest
    # The estimator's sphere is kept without a search when this share of the points lies on it.
    accept_fraction: float = 0.9
    iterations: int = 300  # hypotheses: 3 from each of iterations / 3 seed points
    min_radius_m: float = 0.02
    max_radius_m: float = 0.07
    # "centre": the approach runs from the grasp position to the sphere's centre; "estimator": the
    # estimator's own angles where its sphere is kept (PointNet regresses them).
    orientation: str = "centre"
    seed: int = 0


def inlier_thresholds(resid: np.ndarray, cfg: SupportConfig) -> np.ndarray:
    """Per row of residuals (N, P): ``inlier_m``, widened on noisy depth to 2.5 x the robust scale of the
    residuals near the sphere (the upper median of those below ``max_inlier_m``), at most that. (N,)"""
    near = resid < cfg.max_inlier_m
    n_near = near.sum(axis=1)
    ranked = np.sort(np.where(near, resid, np.inf), axis=1)
    mid = ranked[np.arange(len(resid)), np.minimum(n_near // 2, resid.shape[1] - 1)]
    widened = np.clip(2.5 * 1.4826 * mid, cfg.inlier_m, cfg.max_inlier_m)
    return np.where(n_near < 10, cfg.inlier_m, widened)


def sphere_residuals(p: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """| |p - c_k| - r_k | for clouds p (N, P, 3) and spheres c (N, K, 3), r (N, K) -> (N, K, P)."""
    d2 = (
        np.sum(p * p, axis=2)[:, None, :]
        - 2.0 * (c @ p.transpose(0, 2, 1))
        + np.sum(c * c, axis=2)[:, :, None]
    )
    return np.abs(np.sqrt(np.maximum(d2, 0.0)) - r[:, :, None])


def local_hypotheses(p: np.ndarray, cfg: SupportConfig, rng: np.random.Generator) -> np.ndarray:
    """(N, K, 4) point indices per cloud: a random first point and 3 random others among its
    ``neighbours`` nearest (the points of one fruit: 3 mm voxels put ~100 points on an apple's cap).
    Each seed gives 3 hypotheses, from 9 different neighbours drawn in one random order."""
    n, P = p.shape[:2]
    k = min(cfg.neighbours, P - 1)
    n_seeds = min(P, max(cfg.iterations // 3, 1))  # 3 hypotheses a seed
    seeds = np.argsort(rng.random((n, P)), axis=1)[:, :n_seeds]  # (N, S) without replacement
    p32 = p.astype(np.float32)
    ps = np.take_along_axis(p32, seeds[..., None], axis=1)  # (N, S, 3)
    # + |p_seed|^2 would be the same along a row: left out
    d2 = np.sum(p32 * p32, axis=2)[:, None, :] - 2.0 * (ps @ p32.transpose(0, 2, 1))
    np.put_along_axis(d2, seeds[..., None], np.inf, axis=2)  # never the seed itself
    cand = np.argpartition(d2, k - 1, axis=2)[:, :, :k]  # (N, S, k) nearest of each seed
    draws = min(9, k)
    order = np.argpartition(rng.random(cand.shape, np.float32), draws - 1, axis=2)[:, :, :draws]
    others = np.take_along_axis(cand, order, axis=2)  # (N, S, 9): 3 hypotheses' 3 others
    if draws < 9:  # fewer neighbours than 9: the 3 hypotheses of a seed share some
        others = others[:, :, np.arange(9) % draws]
    others = others.reshape(n, n_seeds * 3, 3)
    return np.concatenate([np.repeat(seeds, 3, axis=1)[..., None], others], axis=2)


def fit_spheres_lsq(p: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Algebraic least-squares spheres through the points of each cloud whose weight is 1: p (N, P, 3),
    w (N, P) -> (centres (N, 3), radii (N,)); NaN where fewer than 4 points count."""
    A = np.concatenate([2.0 * p, np.ones((*p.shape[:2], 1))], axis=2)  # (N, P, 4)
    b = np.sum(p * p, axis=2)
    Aw = A * w[..., None]
    AtA = Aw.transpose(0, 2, 1) @ A
    Atb = (Aw.transpose(0, 2, 1) @ b[..., None])[..., 0]
    sol = np.full((len(p), 4), np.nan)
    ok = (w.sum(axis=1) >= 4) & (np.abs(np.linalg.det(AtA)) > 1e-30)
    if ok.any():
        sol[ok] = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]
    c = sol[:, :3]
    return c, np.sqrt(np.maximum(sol[:, 3] + np.sum(c * c, axis=1), 0.0))


def best_supported_spheres(
    pts: np.ndarray, cfg: SupportConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Clouds (N, P, 3) metres -> (centres (N, 3), radii (N,), inlier masks (N, P), found (N,)): the sphere
    most points of each cloud lie on (locally sampled RANSAC, then two LSQ refits on its inliers); ``found``
    False where no hypothesis is a fruit (a cloud of fewer than 5 points, or none in the radius bounds)."""
    n, P = pts.shape[:2]
    mean = pts.mean(axis=1, dtype=np.float64)
    p = pts.astype(np.float64) - mean[:, None, :]
    if P < 5:
        return mean, np.full(n, np.nan), np.zeros((n, P), bool), np.zeros(n, bool)
    s = np.take_along_axis(p[:, None, :, :], local_hypotheses(p, cfg, rng)[..., None], axis=2)  # N,K,4,3
    A = np.concatenate([2.0 * s, np.ones((*s.shape[:3], 1))], axis=3)
    b = np.sum(s * s, axis=3)
    good = np.abs(np.linalg.det(A)) > 1e-15
    sol = np.full(b.shape, np.nan)
    sol[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    c = sol[..., :3]
    r = np.sqrt(np.maximum(sol[..., 3] + np.sum(c * c, axis=2), 0.0))
    # A fruit's sphere: in the radius bounds, its centre behind the nearest point (the camera sees the
    # convex side).
    z_min = p[:, :, 2].min(axis=1)
    ok = good & (r >= cfg.min_radius_m) & (r <= cfg.max_radius_m) & (c[..., 2] > z_min[:, None])
    found = ok.any(axis=1)
    c, r = np.where(ok[..., None], c, 0.0), np.where(ok, r, 0.0)
    # Preemptive scoring (Nister 2005): every hypothesis is counted on a random subset of the points,
    # the best few on all of them. A full count of 300 hypotheses x 200 points per fruit was most of the
    # stage's time on a dense tree.
    subset = np.argsort(rng.random((n, P)), axis=1)[:, : min(P, SCORE_POINTS)]
    p_sub = np.take_along_axis(p, subset[..., None], axis=1).astype(np.float32)
    c32, r32 = c.astype(np.float32), r.astype(np.float32)
    votes = np.where(ok, (sphere_residuals(p_sub, c32, r32) < cfg.inlier_m).sum(axis=2), -1)
    top = np.argsort(-votes, axis=1, kind="stable")[:, : min(FINALISTS, votes.shape[1])]  # (N, F)
    c_top, r_top = np.take_along_axis(c, top[..., None], axis=1), np.take_along_axis(r, top, axis=1)
    resid = sphere_residuals(p.astype(np.float32), c_top.astype(np.float32), r_top.astype(np.float32))
    ok_top = np.take_along_axis(ok, top, axis=1)
    best = np.argmax(np.where(ok_top, (resid < cfg.inlier_m).sum(axis=2), -1), axis=1)
    rows = np.arange(n)
    centre, radius = c_top[rows, best], r_top[rows, best]
    e = resid[rows, best].astype(np.float64)
    inl = e < inlier_thresholds(e, cfg)[:, None]
    active = found.copy()
    for _ in range(2):  # a refit that leaves the bounds keeps the sphere before it, and ends that row
        c2, r2 = fit_spheres_lsq(p, (inl & active[:, None]).astype(np.float64))
        active &= (
            (inl.sum(axis=1) >= 4) & (r2 >= cfg.min_radius_m) & (r2 <= cfg.max_radius_m) & (c2[:, 2] > z_min)
        )
        if not active.any():
            break
        centre[active], radius[active] = c2[active], r2[active]
        e = sphere_residuals(p, centre[:, None, :], radius[:, None])[:, 0]
        inl = np.where(active[:, None], e < inlier_thresholds(e, cfg)[:, None], inl)
    return centre + mean, radius, inl & found[:, None], found


def support_check(points: np.ndarray, g: GraspEstimate, cfg: SupportConfig, rng: np.random.Generator) -> int:
    """In place: each valid row's sphere becomes the one its cloud supports best (the estimator's when it
    has at least as many inliers as ``best_supported_spheres``'s), and its grasp position the mean of that
    sphere's inliers (the visible part of that fruit: the paper's visible centre, without the points of
    a neighbour or a leaf in the mask). The orientation stays the estimator's when its sphere is kept,
    else it runs from the new position to the new centre. -> rows whose sphere was replaced."""
    rows = np.flatnonzero(g.valid)
    if not len(rows):
        return 0
    P = np.asarray(points, np.float64)[rows]
    c0, r0 = g.centre_m[rows].astype(np.float64), g.radius_m[rows].astype(np.float64)
    e0 = np.abs(np.linalg.norm(P - c0[:, None, :], axis=2) - r0[:, None])
    inl0 = e0 < inlier_thresholds(e0, cfg)[:, None]
    # Most points on the estimator's sphere: one fruit's cloud, nothing to look for.
    search = inl0.mean(axis=1) < cfg.accept_fraction
    c, r, inl = c0.copy(), r0.copy(), inl0.copy()
    replaced = np.zeros(len(rows), bool)
    if search.any():
        cs, rs, inls, found = best_supported_spheres(P[search], cfg, rng)
        better = found & (inls.sum(axis=1) > inl0[search].sum(axis=1))
        idx = np.flatnonzero(search)[better]
        c[idx], r[idx], inl[idx] = cs[better], rs[better], inls[better]
        replaced[idx] = True
    enough = inl.sum(axis=1) >= 4
    position = np.einsum("npd,np->nd", P, inl) / np.maximum(inl.sum(axis=1), 1)[:, None]
    new_angles = enough & (replaced | (cfg.orientation == "centre"))
    theta, phi = angles_from_centres(position, c)
    lim = geometry.ANGLE_LIMIT_RAD
    turned = rows[new_angles]
    g.theta_rad[turned] = np.clip(theta[new_angles], -lim, lim)
    g.phi_rad[turned] = np.clip(phi[new_angles], -lim, lim)
    g.centre_m[turned], g.radius_m[turned] = c[new_angles], r[new_angles]
    moved = rows[enough]
    g.position_m[moved] = position[enough]
    g.T_camera_grasp[moved] = geometry.T_camera_grasps(
        g.position_m[moved], g.theta_rad[moved], g.phi_rad[moved]
    )
    return int(replaced.sum())


class SupportChecked:
    """An estimator followed by ``support_check`` (the grasp estimation service's default)."""

    def __init__(self, inner, cfg: SupportConfig = SupportConfig()):
        self.inner = inner
        self.cfg = cfg
        self.method = inner.method
        self.n_points = getattr(inner, "n_points", None)
        self.replaced = 0  # spheres replaced so far (diagnostics)

    def estimate(self, points: np.ndarray) -> GraspEstimate:
        g = self.inner.estimate(points)
        if len(g):
            self.replaced += support_check(points, g, self.cfg, input_rng(self.cfg.seed, points))
        return g
