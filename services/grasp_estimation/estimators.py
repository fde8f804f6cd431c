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

Here: PointNet and the factory; the returned type in :mod:`.estimate`, the sphere baselines in
:mod:`.spheres`, the support check in :mod:`.support`.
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
)
from services.grasp_estimation.support import SupportChecked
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
        A = JtW.transpose(0, 2, 1) @ J + 1e-9 * np.eye(4)
        b = (JtW.transpose(0, 2, 1) @ e[..., None])[..., 0]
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
