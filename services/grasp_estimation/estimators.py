"""Grasp estimators behind one interface: PointNet (onnxruntime), sphere RANSAC and sphere Hough transform.

Every estimator takes all fruits of a frame at once, ``points`` (N, P, 3) float32, absolute metres in the
camera optical frame O (the output of ``services.cloud_processing.preprocess.preprocess_fruit``), and
returns one ``GraspEstimate``: the fitted sphere (centre, radius), the grasp position (the visible-part
centre = the cloud mean) and the approach angles θ, φ of ``services.runtime.geometry`` (the direction
from the visible centre to the sphere centre), plus the 4x4 ``T_camera_grasp``.

PointNet regresses θ, φ directly (the paper); the baselines derive them from the fitted centre and the
visible centre. ``decode_pointnet`` is THE decoding of the network's unit-free outputs (scale S from the
model metadata, ×π/4, the radius filter for the paper's failure mode), used by the service and by
``pomona eval grasp`` alike.

Here: PointNet, the factory and the support check; the returned type in :mod:`.estimate`, the sphere
baselines in :mod:`.spheres`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.grasp_estimation.estimate import (
    GraspEstimate,
    angles_from_centres,
    check_points,
    make_grasp_estimate,
)
from services.grasp_estimation.spheres import (
    HoughConfig,
    HoughEstimator,
    RansacConfig,
    RansacEstimator,
    fit_sphere_lsq,
    input_rng,
)
from services.runtime import geometry

GRASP_METHODS = ("pointnet", "ransac", "hough")
POINTNET_MODEL_NAME = "pointnet_grasp"  # metadata field "model" of the shipped ONNX file


# --------------------------------------------------------------------------------------------- PointNet


@dataclass(frozen=True)
class PointNetConfig:
    min_radius_m: float = 0.02  # below: "radius_below_threshold" (the paper's defective-depth failure)
    max_radius_m: float = 0.07
    orientation: str = "network"  # "network": the regressed θ, φ; "centre": from predicted centre and v
    # Robust sphere refinement of the network's centre and radius (Tukey-weighted Gauss-Newton on the same
    # 200 points, started from the network's sphere). False: the network's output alone (the paper's).
    refine: bool = True
    refine_iterations: int = 8
    refine_tukey_k: float = 2.5  # residuals beyond k x the robust residual scale get weight 0
    refine_min_scale_m: float = 0.0015  # floor of that scale (the sensor's noise)
    refine_max_shift_m: float = 0.015  # a refinement moving the centre further is dropped (network kept)
    # Beyond this robust residual scale the cloud is too noisy for a fit to beat the network (σ >= 5 mm in
    # the noise sweep): the network's sphere is kept.
    refine_max_scale_m: float = 0.005
    # Test-time augmentation (ray-frame models only): the cloud also rolled by 360°/k about its viewing ray
    # k - 1 times, in the same onnxruntime call; the de-rotated predictions are averaged.
    tta_rolls: int = 1


def refine_spheres(
    points: np.ndarray, centre_m: np.ndarray, radius_m: np.ndarray, cfg: PointNetConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Tukey-weighted Gauss-Newton sphere fit, per fruit, from a starting sphere.

    points (N, P, 3), centre_m (N, 3), radius_m (N,) metres in O -> refined (centre (N, 3), radius (N,)).
    Points far from the starting sphere (leaves, neighbours, outliers) get no weight, so the start must be
    close (the network's prediction is); a fit that leaves the radius bounds, moves the centre by more than
    ``refine_max_shift_m`` or ends with a robust residual scale above ``refine_max_scale_m`` falls back to
    the start.
    """
    P = np.asarray(points, np.float64)
    c0 = np.asarray(centre_m, np.float64).reshape(-1, 3)
    r0 = np.asarray(radius_m, np.float64).reshape(-1)
    c, r = c0.copy(), r0.copy()
    for _ in range(cfg.refine_iterations):
        diff = P - c[:, None, :]
        dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-9)
        e = dist - r[:, None]
        scale = np.maximum(1.4826 * np.median(np.abs(e), axis=1), cfg.refine_min_scale_m)
        u = e / (cfg.refine_tukey_k * scale[:, None])
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        J = np.concatenate([-diff / dist[..., None], -np.ones_like(e)[..., None]], axis=2)  # d e / d (c, r)
        JtW = J * w[..., None]
        A = np.einsum("npi,npj->nij", JtW, J) + 1e-9 * np.eye(4)
        b = np.einsum("npi,np->ni", JtW, e)
        step = -np.linalg.solve(A, b[..., None])[..., 0]
        c += step[:, :3]
        r += step[:, 3]
    resid = np.linalg.norm(P - c[:, None, :], axis=2) - r[:, None]
    final_scale = 1.4826 * np.median(np.abs(resid), axis=1)
    bad = (
        ~np.isfinite(r)
        | ~(final_scale <= cfg.refine_max_scale_m)
        | ~np.isfinite(c).all(axis=1)
        | (np.linalg.norm(c - c0, axis=1) > cfg.refine_max_shift_m)
        | (r < cfg.min_radius_m)
        | (r > cfg.max_radius_m)
    )
    c[bad], r[bad] = c0[bad], r0[bad]
    return c, r


INPUT_FRAMES = ("camera", "ray")


def ray_rotation(cloud_centre_m: np.ndarray) -> np.ndarray:
    """(N, 3) cloud centres in O -> (N, 3, 3) R with R @ u = (0, 0, 1), u the unit viewing ray to the centre.

    The smallest rotation doing so (no roll), as in Frustum PointNets' frustum rotation: in the "ray" frame
    every fruit is seen straight ahead, wherever it sits in the image.
    """
    u = np.asarray(cloud_centre_m, np.float64).reshape(-1, 3)
    u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    k = np.cross(u, np.array([0.0, 0.0, 1.0]))  # axis * sin(angle)
    cos = u[:, 2]
    K = np.zeros((len(u), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
    return np.eye(3)[None] + K + (K @ K) / np.maximum(1.0 + cos, 1e-12)[:, None, None]


def network_input(points: np.ndarray, input_frame: str = "camera") -> tuple[np.ndarray, np.ndarray]:
    """(N, P, 3) absolute metres in O -> (network input (N, P, 3) float32, cloud centres (N, 3) float32).

    The input is the cloud minus its mean, in O ("camera") or rotated into the ray frame ("ray").
    """
    pts = np.asarray(points, np.float32)
    centre = pts.mean(axis=1)
    centred = pts - centre[:, None, :]
    if input_frame == "ray":
        centred = np.einsum("nij,npj->npi", ray_rotation(centre), centred)
    elif input_frame != "camera":
        raise ValueError(f"input_frame: one of {INPUT_FRAMES}, got {input_frame!r}")
    return np.ascontiguousarray(centred, dtype=np.float32), centre


def unit_targets(
    cloud_centre_m: np.ndarray,
    centre_m: np.ndarray,
    radius_m: np.ndarray,
    theta: np.ndarray,
    phi: np.ndarray,
    scale_m: float,
    input_frame: str = "camera",
) -> np.ndarray:
    """The truth as the network should output it, (N, 6) float32: the exact inverse of ``decode_pointnet``."""
    cc = np.asarray(cloud_centre_m, np.float64).reshape(-1, 3)
    offset = np.asarray(centre_m, np.float64) - cc
    th, ph = np.asarray(theta, np.float64), np.asarray(phi, np.float64)
    if input_frame == "ray":
        R = ray_rotation(cc)
        offset = np.einsum("nij,nj->ni", R, offset)
        d = np.einsum("nij,nj->ni", R, geometry.approach_direction_optical(th, ph))
        th, ph = geometry.approach_angles(np.zeros_like(d), d)
    lim = geometry.ANGLE_LIMIT_RAD
    unit = np.concatenate(
        [
            offset / scale_m,
            (np.asarray(radius_m) / scale_m)[:, None],
            (th / lim)[:, None],
            (ph / lim)[:, None],
        ],
        axis=1,
    )
    return unit.astype(np.float32)


def decode_pointnet(
    unit: np.ndarray,
    cloud_centre_m: np.ndarray,
    scale_m: float,
    cfg: PointNetConfig = PointNetConfig(),
    input_frame: str = "camera",
) -> GraspEstimate:
    """The network's activated outputs -> GraspEstimate.

    unit (N, 6) float: [x_u, y_u, z_u, r_u, θ_u, φ_u] (x_u..z_u the offset from the cloud centre to the
    sphere centre / S, r_u = radius / S, θ_u, φ_u = angle / (π/4)), in O or in the ray frame (model
    metadata "input_frame"); cloud_centre_m (N, 3) metres in O; scale_m the model's S (metadata "scale_m").
    """
    unit = np.asarray(unit, np.float64).reshape(-1, 6)
    cloud_centre = np.asarray(cloud_centre_m, np.float64).reshape(-1, 3)
    offset = unit[:, :3] * scale_m
    theta = unit[:, 4] * geometry.ANGLE_LIMIT_RAD
    phi = unit[:, 5] * geometry.ANGLE_LIMIT_RAD
    if input_frame == "ray":
        Rt = np.transpose(ray_rotation(cloud_centre), (0, 2, 1))
        offset = np.einsum("nij,nj->ni", Rt, offset)
        d = np.einsum("nij,nj->ni", Rt, geometry.approach_direction_optical(theta, phi))
        theta, phi = geometry.approach_angles(np.zeros_like(d), d)
    elif input_frame != "camera":
        raise ValueError(f"input_frame: one of {INPUT_FRAMES}, got {input_frame!r}")
    centre = cloud_centre + offset
    radius = unit[:, 3] * scale_m
    if cfg.orientation == "centre":
        theta, phi = angles_from_centres(cloud_centre, centre)
    elif cfg.orientation != "network":
        raise ValueError(f"PointNetConfig.orientation: 'network' or 'centre', got {cfg.orientation!r}")
    return make_grasp_estimate(
        centre, radius, cloud_centre, theta, phi, "pointnet", cfg.min_radius_m, cfg.max_radius_m
    )


def _roll_rotations(k: int) -> np.ndarray:
    a = 2.0 * np.pi * np.arange(k) / k
    R = np.zeros((k, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = (
        np.cos(a),
        -np.sin(a),
        np.sin(a),
        np.cos(a),
        1.0,
    )
    return R


def _combine_rolls(unit: np.ndarray, rolls: np.ndarray) -> np.ndarray:
    """(k, N, 6) unit outputs on rolled inputs -> (N, 6): offsets and approach directions rotated back, averaged."""
    lim = geometry.ANGLE_LIMIT_RAD
    Rt = np.transpose(rolls, (0, 2, 1))[:, None]  # (k, 1, 3, 3)
    offset = np.einsum("knij,knj->kni", Rt, unit[..., :3].astype(np.float64)).mean(axis=0)
    d = geometry.approach_direction_optical(unit[..., 4] * lim, unit[..., 5] * lim)
    d = np.einsum("knij,knj->kni", Rt, d).mean(axis=0)
    theta, phi = geometry.approach_angles(np.zeros_like(d), d)
    r = unit[..., 3].mean(axis=0)
    return np.concatenate([offset, r[:, None], (theta / lim)[:, None], (phi / lim)[:, None]], axis=1).astype(
        np.float32
    )


class PointNetEstimator:
    """PointNet on onnxruntime: ``network_input`` -> the model -> ``decode_pointnet`` (see the model card)."""

    method = "pointnet"

    def __init__(self, model_path: Path, intra_op_threads: int = 1, cfg: PointNetConfig = PointNetConfig()):
        from services.runtime.onnx_meta import ModelMetadataError, require, session_metadata
        from services.runtime.onnx_session import create_session

        self.model_path = Path(model_path)
        self.session = create_session(self.model_path, intra_op_threads=intra_op_threads)
        self.meta = session_metadata(self.session)
        require(self.meta, self.model_path, model=POINTNET_MODEL_NAME)
        for key in ("scale_m", "n_points"):
            if key not in self.meta:
                raise ModelMetadataError(f"{self.model_path}: metadata field '{key}' is missing")
        self.scale_m = float(self.meta["scale_m"])
        self.n_points = int(self.meta["n_points"])
        self.input_frame = str(self.meta.get("input_frame", "camera"))
        if self.input_frame not in INPUT_FRAMES:
            raise ModelMetadataError(
                f"{self.model_path}: metadata field 'input_frame' is {self.input_frame!r}"
            )
        self.cfg = cfg
        self.input_name = self.session.get_inputs()[0].name

    def run_unit(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (N, P, 3) absolute metres -> (unit outputs (N, 6) float32, cloud centres (N, 3) float32)."""
        pts = check_points(points)
        if pts.shape[1] != self.n_points:
            raise ValueError(f"{self.model_path}: expects {self.n_points} points a fruit, got {pts.shape[1]}")
        if len(pts) == 0:
            return np.zeros((0, 6), np.float32), np.zeros((0, 3), np.float32)
        centred, centre = network_input(pts, self.input_frame)
        k = self.cfg.tta_rolls if self.input_frame == "ray" else 1
        if k <= 1:
            (unit,) = self.session.run(None, {self.input_name: centred})
            return unit, centre
        rolls = _roll_rotations(k)  # (k, 3, 3) about the ray (+z)
        batch = np.einsum("kij,npj->knpi", rolls, centred).reshape(k * len(pts), *centred.shape[1:])
        (unit,) = self.session.run(None, {self.input_name: np.ascontiguousarray(batch, dtype=np.float32)})
        return _combine_rolls(unit.reshape(k, len(pts), 6), rolls), centre

    def estimate(self, points: np.ndarray) -> GraspEstimate:
        unit, centre = self.run_unit(points)
        g = decode_pointnet(unit, centre, self.scale_m, self.cfg, self.input_frame)
        if self.cfg.refine and len(g):
            ok = g.valid  # a filtered (e.g. tiny) sphere stays filtered
            c, r = refine_spheres(np.asarray(points)[ok], g.centre_m[ok], g.radius_m[ok], self.cfg)
            g.centre_m[ok], g.radius_m[ok] = c.astype(np.float32), r.astype(np.float32)
        return g


# --------------------------------------------------------------------------------------------- factory


def _build_cfg(cls, method: str, method_cfg: dict):
    from services.runtime.config import from_dict

    return from_dict(cls, method_cfg, f"{method} options")


def make_estimator(method: str, model_path: Path | None = None, intra_op_threads: int = 1, **method_cfg):
    """One of GRASP_METHODS -> an estimator with ``.estimate(points (N, P, 3)) -> GraspEstimate``.

    ``model_path`` (PointNet only) defaults to ``models_dir()/pointnet.onnx``; ``method_cfg`` are fields of
    PointNetConfig, RansacConfig or HoughConfig.
    """
    if method == "pointnet":
        from services.runtime.paths import models_dir

        path = Path(model_path) if model_path is not None else models_dir() / "pointnet.onnx"
        return PointNetEstimator(path, intra_op_threads, _build_cfg(PointNetConfig, method, method_cfg))
    if method == "ransac":
        return RansacEstimator(_build_cfg(RansacConfig, method, method_cfg))
    if method == "hough":
        return HoughEstimator(_build_cfg(HoughConfig, method, method_cfg))
    raise ValueError(f"unknown grasp method {method!r}; choose one of {GRASP_METHODS}")


# ------------------------------------------------------------------------------------- support check


@dataclass(frozen=True)
class SupportConfig:
    """The sphere a cloud supports best, and the grasp position on it (``support_check``).

    On a tree, half the masks spill onto a touching neighbour or a leaf: the cloud then holds two or
    more surfaces, its mean lies between them, and a whole-cloud fit (the network's, an LSQ or 4-point
    RANSAC with uniform samples) lands between the fruits. A locally sampled RANSAC (the 3 other points
    of each hypothesis drawn among the first's ``neighbours`` nearest: the points of one fruit) finds the
    dominant fruit's sphere; the estimator's sphere is kept when it has as many inliers.
    """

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


def _local_hypotheses(p: np.ndarray, cfg: SupportConfig, rng: np.random.Generator) -> np.ndarray:
    """(K, 4) point indices: a random first point and 3 random others among its ``neighbours`` nearest
    (the points of one fruit: 3 mm voxels put ~100 points on an apple's cap)."""
    n = len(p)
    k = min(cfg.neighbours, n - 1)
    seeds = rng.choice(n, min(n, max(cfg.iterations // 3, 1)), replace=False)  # 3 hypotheses a seed
    d2 = np.sum(p * p, axis=1)[None] - 2.0 * (p[seeds] @ p.T)  # + |p_seed|^2: the same along a row
    d2[np.arange(len(seeds)), seeds] = np.inf  # never the seed itself
    cand = np.repeat(np.argpartition(d2, k - 1, axis=1)[:, :k], 3, axis=0)  # (K, k) nearest of each seed
    pick = np.argpartition(rng.random(cand.shape), 3, axis=1)[:, :3]
    return np.concatenate([np.repeat(seeds, 3)[:, None], np.take_along_axis(cand, pick, axis=1)], axis=1)


def _sphere_residuals(p: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """| |p - c_k| - r_k | for every hypothesis k and point: (K, P)."""
    d2 = np.sum(p * p, axis=1)[None] - 2.0 * (c @ p.T) + np.sum(c * c, axis=1)[:, None]
    return np.abs(np.sqrt(np.maximum(d2, 0.0)) - r[:, None])


def best_supported_sphere(
    pts: np.ndarray, cfg: SupportConfig, rng: np.random.Generator
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """One cloud (P, 3) metres -> (centre (3,), radius, inlier mask (P,)) of the sphere most points lie on
    (locally sampled RANSAC, LSQ refits on the inliers), or None when no hypothesis is a fruit."""
    mean = pts.mean(axis=0).astype(np.float64)
    p = pts.astype(np.float64) - mean
    if len(p) < 5:
        return None
    s = p[_local_hypotheses(p, cfg, rng)]  # (K, 4, 3)
    A = np.concatenate([2.0 * s, np.ones((len(s), 4, 1))], axis=2)
    b = np.sum(s * s, axis=2)
    good = np.abs(np.linalg.det(A)) > 1e-15
    if not good.any():
        return None
    sol = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    c = sol[:, :3]
    r = np.sqrt(np.maximum(sol[:, 3] + np.sum(c * c, axis=1), 0.0))
    # A fruit's sphere: in the radius bounds, its centre behind the nearest point (the camera sees the
    # convex side).
    z_min = p[:, 2].min()
    ok = (r >= cfg.min_radius_m) & (r <= cfg.max_radius_m) & (c[:, 2] > z_min)
    if not ok.any():
        return None
    c, r = c[ok], r[ok]
    resid = _sphere_residuals(p, c, r)
    best = int(np.argmax((resid < cfg.inlier_m).sum(axis=1)))
    centre, radius = c[best], float(r[best])
    e = resid[best]
    inl = e < _inlier_threshold(e, cfg)
    for _ in range(2):
        if inl.sum() < 4:
            break
        c2, r2 = fit_sphere_lsq(p[inl])
        if not (cfg.min_radius_m <= r2 <= cfg.max_radius_m and c2[2] > z_min):
            break
        centre, radius = c2, r2
        e = _sphere_residuals(p, centre[None], np.array([radius]))[0]
        inl = e < _inlier_threshold(e, cfg)
    return centre + mean, radius, inl


def _inlier_threshold(resid: np.ndarray, cfg: SupportConfig) -> float:
    """``inlier_m``, widened on noisy depth to 2.5 x the robust scale of the residuals near the sphere."""
    near = resid[resid < cfg.max_inlier_m]
    if len(near) < 10:
        return cfg.inlier_m
    mid = np.partition(near, len(near) // 2)[len(near) // 2]
    return float(min(max(cfg.inlier_m, 2.5 * 1.4826 * mid), cfg.max_inlier_m))


def support_check(points: np.ndarray, g: GraspEstimate, cfg: SupportConfig, rng: np.random.Generator) -> int:
    """In place: each valid row's sphere becomes the one its cloud supports best (the estimator's when it
    has at least as many inliers as ``best_supported_sphere``'s), and its grasp position the mean of that
    sphere's inliers (the visible part of that fruit: the paper's visible centre, without the points of
    a neighbour or a leaf in the mask). The orientation stays the estimator's when its sphere is kept,
    else it runs from the new position to the new centre. -> rows whose sphere was replaced."""
    pts = np.asarray(points, np.float64)
    replaced = 0
    for i in np.flatnonzero(g.valid):
        P = pts[i]
        c0, r0 = g.centre_m[i].astype(np.float64), float(g.radius_m[i])
        e0 = np.abs(np.linalg.norm(P - c0, axis=1) - r0)
        inl0 = e0 < _inlier_threshold(e0, cfg)
        # Most points on the estimator's sphere: one fruit's cloud, nothing to look for.
        fit = best_supported_sphere(P, cfg, rng) if inl0.mean() < cfg.accept_fraction else None
        if fit is not None and fit[2].sum() > inl0.sum():
            c, r, inl = fit
            replaced += 1
            new_centre = True
        else:
            c, r, inl, new_centre = c0, r0, inl0, False
        if inl.sum() < 4:
            continue
        position = P[inl].mean(axis=0)
        if new_centre or cfg.orientation == "centre":
            theta, phi = angles_from_centres(position[None], c[None])
            lim = geometry.ANGLE_LIMIT_RAD
            g.theta_rad[i] = np.clip(theta[0], -lim, lim)
            g.phi_rad[i] = np.clip(phi[0], -lim, lim)
            g.centre_m[i], g.radius_m[i] = c, r
        g.position_m[i] = position
        g.T_camera_grasp[i] = geometry.T_camera_grasp(position, float(g.theta_rad[i]), float(g.phi_rad[i]))
    return replaced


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


def estimator_from_config(cfg) -> object:
    """The estimator the grasp estimation service runs for ``cfg`` (a ``GraspEstimationConfig``): the
    method, then the support check where ``cfg.support.enabled``. ``pomona infer`` and ``bench pipeline``
    build theirs here too, so that they measure what the service does."""
    est = make_estimator(
        cfg.method,
        Path(cfg.model_path) if cfg.model_path else None,
        intra_op_threads=cfg.intra_op_threads,
        **cfg.method_options,
    )
    return SupportChecked(est, cfg.support) if cfg.support.enabled else est
