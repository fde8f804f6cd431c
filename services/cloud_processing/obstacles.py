"""What the camera saw around the fruit, for the approach's occupancy check (pure; no bus).

The detections carry the frame's depth decimated (``Detections.scene_depth``): leaves, branches and fruit
that no box holds are in it. Cloud processing back-projects it, keeps the points within reach of a
gripper's approach to some fruit it made a cloud of (``near_m`` of its centre: one KD-tree query), thins them to one per
``voxel_m`` voxel (open3d's voxel_down_sample) and sends them on with the clouds
(``FruitClouds.obstacle_points_m``): the pose consumer never needs the frame itself.
"""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m
from services.cloud_processing.preprocess import points_from_mask, voxel_downsample


def scene_points(det: m.Detections) -> np.ndarray:
    """``det.scene_depth`` back-projected: (M, 3) float32 metres, optical frame (empty when not sent).

    A sample of column j, row i is frame pixel (j s, i s) for stride s: the intrinsics divided by s."""
    if det.scene_depth is None or det.scene_stride_px <= 0 or det.intrinsics is None:
        return np.zeros((0, 3), np.float32)
    s = float(det.scene_stride_px)
    depth = det.scene_depth.depth
    depth_mm = (
        depth
        if det.depth_scale_m == 0.001
        else np.round(depth.astype(np.float64) * det.depth_scale_m * 1000).astype(np.uint16)
    )
    intr = det.intrinsics
    return points_from_mask(
        np.ones(depth.shape, bool),
        depth_mm,
        intr.fx / s,
        intr.fy / s,
        intr.cx / s,
        intr.cy / s,
        intr.distortion,
        intr.distortion_model,
    )


def obstacle_points(
    det: m.Detections, centres_m: np.ndarray, near_m: float, voxel_m: float, max_points: int
) -> np.ndarray:
    """The scene points within ``near_m`` of any fruit centre (``centres_m`` (K, 3), optical frame), one
    per ``voxel_m`` voxel, at most ``max_points`` (the nearest to a fruit kept) -> (M, 3) float32.

    One KD-tree of the fruit centres per frame (scipy's cKDTree): each scene point asks for its nearest
    fruit once, so the cost grows with the points, not with points x fruit."""
    pts = scene_points(det)
    centres = np.asarray(centres_m, np.float32).reshape(-1, 3)
    if not len(pts) or not len(centres) or near_m <= 0:
        return np.zeros((0, 3), np.float32)
    from scipy.spatial import cKDTree

    tree = cKDTree(centres)
    d, _ = tree.query(pts, distance_upper_bound=near_m)  # inf beyond near_m
    near = pts[d <= near_m]
    if len(near) and voxel_m > 0:
        near = voxel_downsample(near, voxel_m)
    if len(near) > max_points:
        dn, _ = tree.query(near)
        near = near[np.argsort(dn, kind="stable")[:max_points]]
    return np.ascontiguousarray(near, np.float32)
