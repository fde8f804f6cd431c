"""The one definition of Pomona's grasp geometry: the paper's grasp pose T_GP, in the frames below.

Frames
- O: camera optical frame (x right, y down, z forward). Every point and centre on the wire is in O.
- B: camera body frame (x along the viewing axis, y left, z up): x_B = z_O, y_B = -x_O, z_B = -y_O.

Grasp angles
- The approach direction ``d`` is the unit vector from the visible-part centre ``v`` to the apple
  centre ``c`` (the way the gripper moves in), expressed in B.
- ``theta = atan2(d_y, d_x)`` (about Z), ``phi = -asin(d_z)`` (about Y), so
  ``d = (cos θ cos φ, sin θ cos φ, -sin φ)``: the first column of the paper's T_GP.
  θ = φ = 0 is a head-on approach along the viewing axis. Both are limited to ±π/4.
"""

from __future__ import annotations

import numpy as np

ANGLE_LIMIT_RAD = np.pi / 4

# Columns are B's axes written in O. p_O = R_OPTICAL_BODY @ p_B.
R_OPTICAL_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def optical_to_body(v_O: np.ndarray) -> np.ndarray:
    """(..., 3) vectors in O -> the same vectors in B."""
    v_O = np.asarray(v_O, dtype=np.float64)
    return np.stack([v_O[..., 2], -v_O[..., 0], -v_O[..., 1]], axis=-1)


def body_to_optical(v_B: np.ndarray) -> np.ndarray:
    """(..., 3) vectors in B -> the same vectors in O."""
    v_B = np.asarray(v_B, dtype=np.float64)
    return np.stack([-v_B[..., 1], -v_B[..., 2], v_B[..., 0]], axis=-1)


def approach_angles(
    visible_centre_O: np.ndarray, apple_centre_O: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """θ, φ (radians, unclipped) of the approach from ``v`` to ``c``. Inputs (..., 3) metres in O."""
    d_O = np.asarray(apple_centre_O, np.float64) - np.asarray(visible_centre_O, np.float64)
    norm = np.linalg.norm(d_O, axis=-1, keepdims=True)
    d_B = optical_to_body(d_O / np.maximum(norm, 1e-12))
    theta = np.arctan2(d_B[..., 1], d_B[..., 0])
    phi = -np.arcsin(np.clip(d_B[..., 2], -1.0, 1.0))
    return theta, phi


def approach_direction_optical(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit approach direction (..., 3) in O for angles θ, φ (radians)."""
    theta = np.asarray(theta, np.float64)
    phi = np.asarray(phi, np.float64)
    d_B = np.stack([np.cos(theta) * np.cos(phi), np.sin(theta) * np.cos(phi), -np.sin(phi)], axis=-1)
    return body_to_optical(d_B)


def rotation_body_grasp(theta: float, phi: float) -> np.ndarray:
    """The paper's T_GP rotation (Euler ZYX, θ about Z, φ about Y, ω = 0), in B. (3, 3); with arrays of
    angles (N,), (N, 3, 3)."""
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    zero = np.zeros_like(ct)
    R = np.array([[ct * cp, -st, ct * sp], [st * cp, ct, st * sp], [-sp, zero, cp]], dtype=np.float64)
    return np.moveaxis(R, (0, 1), (-2, -1)) if R.ndim > 2 else R


def T_camera_grasp(position_O: np.ndarray, theta: float, phi: float) -> np.ndarray:
    """4x4 pose of the gripper in the optical frame: its x axis is the approach direction.

    ``position_O`` is the grasp position (the visible-part centre), metres in O.
    """
    T = np.eye(4)
    T[:3, :3] = R_OPTICAL_BODY @ rotation_body_grasp(theta, phi)
    T[:3, 3] = np.asarray(position_O, np.float64)
    return T


def T_camera_grasps(position_O: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``T_camera_grasp`` of N grasps at once: positions (N, 3), angles (N,) -> (N, 4, 4)."""
    theta = np.asarray(theta, np.float64).reshape(-1)
    T = np.tile(np.eye(4), (len(theta), 1, 1))
    T[:, :3, :3] = R_OPTICAL_BODY @ rotation_body_grasp(theta, np.asarray(phi, np.float64).reshape(-1))
    T[:, :3, 3] = np.asarray(position_O, np.float64).reshape(-1, 3)
    return T


def orientation_error_deg(theta_a, phi_a, theta_b, phi_b) -> np.ndarray:
    """Angle (degrees) between the approach directions of two (θ, φ) pairs."""
    da = approach_direction_optical(theta_a, phi_a)
    db = approach_direction_optical(theta_b, phi_b)
    cos = np.clip(np.sum(da * db, axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def sphere_aabb_iou(centre_a: np.ndarray, radius_a, centre_b: np.ndarray, radius_b) -> np.ndarray:
    """IoU of the axis-aligned 3D boxes of two spheres. centres (..., 3) metres, radii (...)."""
    ca, cb = np.asarray(centre_a, np.float64), np.asarray(centre_b, np.float64)
    ra = np.asarray(radius_a, np.float64)[..., None]
    rb = np.asarray(radius_b, np.float64)[..., None]
    lo = np.maximum(ca - ra, cb - rb)
    hi = np.minimum(ca + ra, cb + rb)
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=-1)
    vol_a = (2 * ra[..., 0]) ** 3
    vol_b = (2 * rb[..., 0]) ** 3
    return inter / np.maximum(vol_a + vol_b - inter, 1e-18)


def platform_travel_m(T_base_camera: np.ndarray, T_mount: np.ndarray | None = None) -> np.ndarray:
    """How far the platform has carried the camera from its mounting (``T_mount``, default
    ``default_T_base_camera()``): (3,) metres in the base frame. The synthetic row's camera sends its pose
    in the row's frame, travel included, so that fruit keep their positions from station to station; the
    arm rides on the platform, so its reach moves by this much."""
    mount = default_T_base_camera() if T_mount is None else np.asarray(T_mount, np.float64)
    return np.asarray(T_base_camera, np.float64)[:3, 3] - mount[:3, 3]


def default_T_base_camera(height_m: float = 1.0) -> np.ndarray:
    """The embedded default mounting: camera at ``height_m`` above the base origin, looking along base +x.

    Base frame: x forward, y left, z up (like B), so the rotation is B's axes in O, transposed.
    """
    T = np.eye(4)
    T[:3, :3] = R_OPTICAL_BODY.T
    T[2, 3] = height_m
    return T
