"""What every grasp estimator returns: one :class:`GraspEstimate` for all fruits of a frame (the sphere, the
grasp position and approach angles, the pose), built and filtered by :func:`make_grasp_estimate`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.runtime import geometry


@dataclass
class GraspEstimate:
    """Per fruit (N rows). Metres and radians in the optical frame O.

    centre_m (N, 3) float32 sphere centre; radius_m (N,) float32; position_m (N, 3) float32 grasp position
    (the visible-part centre, i.e. the cloud mean); theta_rad, phi_rad (N,) float32 within ±π/4;
    T_camera_grasp (N, 4, 4) float64 (``geometry.T_camera_grasp``); valid (N,) bool; reason: None or why a
    row is invalid ("radius_below_threshold", "radius_above_threshold", "non_finite", "fit_failed").
    """

    centre_m: np.ndarray
    radius_m: np.ndarray
    position_m: np.ndarray
    theta_rad: np.ndarray
    phi_rad: np.ndarray
    T_camera_grasp: np.ndarray
    valid: np.ndarray
    reason: list[str | None]
    method: str

    def __len__(self) -> int:
        return len(self.radius_m)


def make_grasp_estimate(
    centre_m: np.ndarray,
    radius_m: np.ndarray,
    position_m: np.ndarray,
    theta_rad: np.ndarray,
    phi_rad: np.ndarray,
    method: str,
    min_radius_m: float,
    max_radius_m: float,
    failed: np.ndarray | None = None,
) -> GraspEstimate:
    """Clip the angles to ±π/4, build the poses, apply the radius filter. Inputs as in GraspEstimate."""
    centre = np.asarray(centre_m, np.float32).reshape(-1, 3)
    radius = np.asarray(radius_m, np.float32).reshape(-1)
    position = np.asarray(position_m, np.float32).reshape(-1, 3)
    lim = geometry.ANGLE_LIMIT_RAD
    theta = np.clip(np.asarray(theta_rad, np.float64).reshape(-1), -lim, lim)
    phi = np.clip(np.asarray(phi_rad, np.float64).reshape(-1), -lim, lim)
    n = len(radius)
    failed = np.zeros(n, bool) if failed is None else np.asarray(failed, bool)
    finite = (
        np.isfinite(centre).all(axis=1)
        & np.isfinite(radius)
        & np.isfinite(position).all(axis=1)
        & np.isfinite(theta)
        & np.isfinite(phi)
    )
    T = np.tile(np.eye(4), (n, 1, 1))
    T[finite] = geometry.T_camera_grasps(position[finite], theta[finite], phi[finite])
    reason: list[str | None] = []
    for i in range(n):
        if failed[i]:
            reason.append("fit_failed")
        elif not finite[i]:
            reason.append("non_finite")
        elif radius[i] < min_radius_m:
            reason.append("radius_below_threshold")  # the paper's failure mode: defective depth
        elif radius[i] > max_radius_m:
            reason.append("radius_above_threshold")
        else:
            reason.append(None)
    valid = np.array([r is None for r in reason], dtype=bool)
    return GraspEstimate(
        centre, radius, position, theta.astype(np.float32), phi.astype(np.float32), T, valid, reason, method
    )


def check_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"grasp estimator: points must be (N, P, 3) float32 metres, got shape {pts.shape}")
    return pts


def angles_from_centres(position_m: np.ndarray, centre_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return geometry.approach_angles(position_m, centre_m)
