"""The harvesting arm and its gripper, described once: a fact about the robot, not about any service.

The pose consumer's clearance check (will the open gripper hit a neighbour?), the simulated arm (how long
does a pick take, does it collide?) and the UR adapter (where is the stand-off point, how fast does it
approach?) all read :class:`ArmSpec`. The defaults are the shipped UR5-class arm's: the UR adapter's
tool speed and acceleration, a straight approach at the speed the pose consumer asks for.

Pure numpy; no bus, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ArmSpec:
    """One pick: from home (where the fruit is dropped) to a stand-off point in front of the fruit at
    ``speed_m_s`` (trapezoidal, ``accel_m_s2``), in along the approach at ``approach_speed_m_s``, close
    the gripper (``grasp_s``), detach (pull and twist, ``detach_s``), back out, home, drop (``drop_s``).
    The open gripper is a cylinder of the fruit's radius + ``finger_clearance_m`` about the approach,
    swept from ``standoff_m`` in front of the fruit's surface to its centre plane."""

    home_xyz_m: list[float] = field(default_factory=lambda: [0.3, 0.0, 1.0])
    speed_m_s: float = 0.25  # free moves (the shipped UR config)
    accel_m_s2: float = 0.5
    approach_speed_m_s: float = 0.1  # the straight approach: commands ask for this, the arm refuses faster
    standoff_m: float = 0.08  # beyond the fruit's surface, where the straight approach starts
    finger_clearance_m: float = 0.01
    grasp_s: float = 0.4  # closing the gripper
    detach_s: float = 0.6  # pull and twist
    drop_s: float = 0.3  # opening the gripper over the bin


def move_s(distance_m: float, speed_m_s: float, accel_m_s2: float) -> float:
    """A straight move with a trapezoidal speed profile (a triangle when too short to reach speed)."""
    d, v, a = max(distance_m, 0.0), speed_m_s, accel_m_s2
    return d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)


def approach_axis(T_base_grasp: np.ndarray) -> np.ndarray:
    """The gripper's approach direction: the pose's x axis (a rotation's column: unit length)."""
    return np.asarray(T_base_grasp, np.float64)[:3, 0]


def standoff_pose(T_base_grasp: np.ndarray, radius_m: float, spec: ArmSpec) -> np.ndarray:
    """The pose where the straight approach starts: ``standoff_m`` beyond the fruit's surface."""
    T = np.asarray(T_base_grasp, np.float64)
    pre = T.copy()
    pre[:3, 3] = T[:3, 3] - approach_axis(T) * (max(float(radius_m), 0.0) + spec.standoff_m)
    return pre


def pick_duration_s(
    T_base_grasp: np.ndarray, radius_m: float, spec: ArmSpec, approach_speed_m_s: float | None = None
) -> float:
    """Seconds of one pick at this pose: home -> stand-off, approach, grasp, detach, back out, home, drop."""
    v_in = approach_speed_m_s or spec.approach_speed_m_s
    inward_m = max(float(radius_m), 0.0) + spec.standoff_m
    pre = standoff_pose(T_base_grasp, radius_m, spec)[:3, 3]
    free_s = move_s(float(np.linalg.norm(pre - np.asarray(spec.home_xyz_m))), spec.speed_m_s, spec.accel_m_s2)
    straight_s = move_s(inward_m, v_in, spec.accel_m_s2)
    return 2 * free_s + 2 * straight_s + spec.grasp_s + spec.detach_s + spec.drop_s


def is_rigid_transform(T: np.ndarray, tol: float = 1e-6) -> bool:
    """A finite 4x4 whose upper-left 3x3 is a proper rotation (orthonormal, det +1) and bottom row
    [0, 0, 0, 1]. Nothing is re-normalised: a pose that is not one is refused, never repaired."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
        and np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(float(np.linalg.det(R)) - 1.0) <= tol
    )


def gripper_intrusion_m(
    T_base_grasp: np.ndarray,
    centre_m: np.ndarray,
    radius_m: float,
    centres_m: np.ndarray,
    radii_m: np.ndarray,
    spec: ArmSpec,
) -> np.ndarray:
    """(K,) how far each sphere (``centres_m`` (K, 3), ``radii_m`` (K,)) reaches into the open gripper's
    path to the fruit (``centre_m``, ``radius_m``) at ``T_base_grasp``; <= 0: clear of it. The gripper
    is a cylinder of radius ``radius_m + spec.finger_clearance_m`` about the pose's x axis through its
    position, from ``spec.standoff_m`` in front of the fruit's surface to its centre plane."""
    T = np.asarray(T_base_grasp, np.float64)
    p = T[:3, 3]
    a = T[:3, 0] / max(float(np.linalg.norm(T[:3, 0])), 1e-12)
    t_lo = -(radius_m + spec.standoff_m)  # along the axis, from the grasp position
    t_hi = float((np.asarray(centre_m, np.float64) - p) @ a)
    q = np.asarray(centres_m, np.float64).reshape(-1, 3) - p
    t = q @ a
    radial = np.linalg.norm(q - t[:, None] * a, axis=1)
    # The distance from each centre to the swept cylinder (a solid, capped at both ends).
    dr = np.maximum(radial - (radius_m + spec.finger_clearance_m), 0.0)
    dt = np.maximum(np.maximum(t_lo - t, t - t_hi), 0.0)
    return np.asarray(radii_m, np.float64).reshape(-1) - np.hypot(dr, dt)
