"""What is in front of the arm: a voxel occupancy map of the canopy in the base frame (pure; no bus).

Fed per processed frame with the obstacle points that came with its grasps (``GraspPoses.obstacle_points_m``:
the decimated depth near the fruit, see services/cloud_processing/obstacles.py). A voxel is occupied once
seen in ``min_hits`` of the frames kept (one noisy sample does not block a pick). Frames decay: only the
last ``keep_frames`` count, and none seen from a camera more than ``max_camera_shift_m`` from the latest
(the platform moved: what the camera sees now replaces what it saw from the last station). A picked
fruit's voxels are cleared (it left the tree).

Why not open3d's VoxelGrid or Octree: neither counts hits per voxel nor forgets by frame, and the query
here is "which occupied voxels lie in this cylinder", a vector test over a few thousand centres. The
voxel keys are numpy integer codes; open3d thins the points upstream (cloud processing).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from services.runtime.gripper import ArmSpec

_BIAS = 1 << 20  # voxel indices are shifted to be >= 0 and packed 21 bits per axis into one int64


@dataclass
class OccupancyConfig:
    """The pose consumer's occupancy map (``enabled`` False: the approach is checked against tracked
    fruit only, as before the canopy reached the planner)."""

    enabled: bool = True
    voxel_m: float = 0.015
    min_hits: int = 2  # frames a voxel must be seen occupied in
    keep_frames: int = 12  # about 4 s at 3 Hz
    max_camera_shift_m: float = 0.25
    # The target's own surface: points within its radius + this of its fitted centre are carved out.
    carve_margin_m: float = 0.015
    # A corridor is blocked when more than this many occupied voxels lie in it (deeper than the check's
    # max_push_m inside the open gripper's cylinder).
    max_voxels_in: int = 6
    # For a fruit whose pick collided (``PoseChecks.strict_after_reasons``): what is in its corridor
    # proved solid, so more than this many voxels deeper than max_push_m itself (no half-voxel
    # allowance) block it. A shallow hit on an apple no detection holds passes the rule above.
    strict_max_voxels_in: int = 0


def _codes(keys: np.ndarray) -> np.ndarray:
    k = keys.astype(np.int64) + _BIAS
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def _keys(codes: np.ndarray) -> np.ndarray:
    mask = (1 << 21) - 1
    return np.stack([(codes >> 42) & mask, (codes >> 21) & mask, codes & mask], axis=1) - _BIAS


class OccupancyMap:
    def __init__(self, cfg: OccupancyConfig | None = None) -> None:
        self.cfg = cfg or OccupancyConfig()
        self.frames: deque[tuple[np.ndarray, np.ndarray]] = deque()  # (camera position, voxel codes)
        self._occupied: np.ndarray | None = None  # cache: occupied voxel centres (K, 3)

    def add(self, points_base_m: np.ndarray, camera_xyz_m: np.ndarray) -> None:
        """One frame's obstacle points (N, 3), base frame, seen from ``camera_xyz_m``."""
        pts = np.asarray(points_base_m, np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        cam = np.asarray(camera_xyz_m, np.float64)
        codes = np.unique(_codes(np.floor(pts / self.cfg.voxel_m)))
        self.frames.append((cam, codes))
        while len(self.frames) > self.cfg.keep_frames:
            self.frames.popleft()
        self.frames = deque(
            (c, k) for c, k in self.frames if np.linalg.norm(c - cam) <= self.cfg.max_camera_shift_m
        )
        self._occupied = None

    def clear_sphere(self, centre_m: np.ndarray, radius_m: float) -> None:
        """Forget every voxel within ``radius_m`` + a voxel of ``centre_m`` (a fruit that was picked)."""
        c = np.asarray(centre_m, np.float64)
        reach = radius_m + self.cfg.voxel_m
        kept = deque()
        for cam, codes in self.frames:
            centres = (_keys(codes) + 0.5) * self.cfg.voxel_m
            kept.append((cam, codes[np.linalg.norm(centres - c, axis=1) > reach]))
        self.frames = kept
        self._occupied = None

    def occupied(self) -> np.ndarray:
        """Centres (K, 3) of the voxels seen in at least ``min_hits`` of the frames kept."""
        if self._occupied is None:
            if not self.frames:
                self._occupied = np.zeros((0, 3))
            else:
                codes, hits = np.unique(np.concatenate([k for _, k in self.frames]), return_counts=True)
                need = min(self.cfg.min_hits, len(self.frames))
                self._occupied = (_keys(codes[hits >= need]) + 0.5) * self.cfg.voxel_m
        return self._occupied

    def near(self, centre_m: np.ndarray, radius_m: float, reach_m: float) -> np.ndarray:
        """Occupied voxel centres within ``reach_m`` of a fruit, its own surface carved out."""
        occ = self.occupied()
        if not len(occ):
            return occ
        d = np.linalg.norm(occ - np.asarray(centre_m, np.float64), axis=1)
        return occ[(d <= reach_m) & (d > radius_m + self.cfg.carve_margin_m)]


def corridor_points_in(
    T_base_grasp: np.ndarray,
    centre_m: np.ndarray,
    radius_m: float,
    points_m: np.ndarray,
    spec: ArmSpec,
    push_m: float,
) -> int:
    """How many of ``points_m`` (K, 3) lie more than ``push_m`` inside the open gripper's path to the fruit
    at ``T_base_grasp`` (the cylinder of ``gripper_intrusion_m``: radius + finger clearance about the
    pose's x axis, from the stand-off to the fruit's centre plane)."""
    pts = np.asarray(points_m, np.float64).reshape(-1, 3)
    if not len(pts):
        return 0
    T = np.asarray(T_base_grasp, np.float64)
    p = T[:3, 3]
    a = T[:3, 0] / max(float(np.linalg.norm(T[:3, 0])), 1e-12)
    t_lo = -(radius_m + spec.standoff_m)
    t_hi = float((np.asarray(centre_m, np.float64) - p) @ a)
    q = pts - p
    t = q @ a
    radial = np.linalg.norm(q - t[:, None] * a, axis=1)
    inside = np.minimum(np.minimum(radius_m + spec.finger_clearance_m - radial, t - t_lo), t_hi - t)
    return int(np.count_nonzero(inside > push_m))
