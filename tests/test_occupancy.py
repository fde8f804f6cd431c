"""The approach checked against what the camera saw: a fruit hidden behind a leaf, never boxed by the
detector, blocks the approach to its neighbour (pure: the decimated depth -> obstacle points -> the
occupancy map -> the target book; no bus)."""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m
from services.cloud_processing.obstacles import obstacle_points
from services.pose_consumer.config import PoseChecks
from services.pose_consumer.core import TargetBook
from services.pose_consumer.occupancy import OccupancyConfig, OccupancyMap, corridor_points_in
from services.runtime.geometry import default_T_base_camera
from services.runtime.gripper import ArmSpec, gripper_intrusion_m

W, H, F = 320, 240, 300.0
INTR = m.CameraIntrinsics(fx=F, fy=F, cx=W / 2, cy=H / 2, width=W, height=H)
A = (np.array([0.0, 0.0, 0.6]), 0.04)  # the target, camera optical frame
HIDDEN = (np.array([0.04, 0.0, 0.52]), 0.04)  # in A's path, its middle behind the leaf
LEAF = (np.array([0.04, 0.0, 0.475]), 0.02)  # a disc facing the camera


def _render(spheres, discs, wall_z_m=1.5) -> np.ndarray:
    """Depth (H, W) uint16 mm of spheres and camera-facing discs before a wall, ray-cast per pixel."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - INTR.cx) / F, (v - INTR.cy) / F, np.ones_like(u, float)], axis=-1)
    z = np.full((H, W), wall_z_m)
    for c, r in spheres:  # |s d - c| = r along the ray d (z component 1): nearest root
        a, b, cc = (d * d).sum(-1), (d * c).sum(-1), c @ c - r * r
        disc = b * b - a * cc
        s = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        z = np.minimum(z, s)
    for c, r in discs:
        s = c[2]
        hit = np.hypot(d[..., 0] * s - c[0], d[..., 1] * s - c[1]) <= r
        z = np.where(hit, np.minimum(z, s), z)
    return np.round(z * 1000).astype(np.uint16)


def _detections(depth: np.ndarray, stride: int = 4) -> m.Detections:
    """What recognition sends: A boxed (only A); the decimated scene depth."""
    return m.Detections(
        header=m.make_header(m.Detections.SCHEMA, "r", "c", 0, 0),
        image_width=W,
        image_height=H,
        intrinsics=INTR,
        scene_depth=m.DepthCrop(x0=0, y0=0, depth=np.ascontiguousarray(depth[::stride, ::stride])),
        scene_stride_px=stride,
    )


def _book(occupancy: OccupancyMap | None) -> TargetBook:
    """A book holding fruit A, seen straight from the camera (its approach: the line of sight)."""
    T_bc = default_T_base_camera()
    c, r = A
    u = c / np.linalg.norm(c)
    y = np.cross([0.0, 1.0, 0.0], u)
    y /= np.linalg.norm(y)
    T_cg = np.eye(4)
    T_cg[:3, :3] = np.stack([u, y, np.cross(u, y)], axis=1)
    T_cg[:3, 3] = c - 0.66 * r * u  # the visible cap's centre
    g = m.Grasp(
        detection_index=0,
        centre_m=c.astype(np.float32),
        radius_m=r,
        position_m=T_cg[:3, 3].astype(np.float32),
        T_camera_grasp=T_cg,
    )
    book = TargetBook(PoseChecks(min_views=1, max_age_s=10.0), max_queue=4, occupancy=occupancy)
    assert book.offer(7, T_bc @ T_cg, r, 0.0, 0, grasp=g) is None
    return book


def _map_of(depth: np.ndarray, frames: int = 2) -> OccupancyMap:
    det = _detections(depth)
    pts = obstacle_points(det, A[0][None], near_m=0.2, voxel_m=0.01, max_points=6000)
    T = default_T_base_camera()
    occ = OccupancyMap(OccupancyConfig())
    for _ in range(frames):
        occ.add(pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3], T[:3, 3])
    return occ


def test_a_fruit_hidden_behind_a_leaf_blocks_the_approach_to_its_neighbour():
    depth = _render([A, HIDDEN], [LEAF])
    # The hidden fruit is behind the leaf where the detector would look: its middle is leaf.
    centre_px = (int(INTR.cx + F * HIDDEN[0][0] / HIDDEN[0][2]), int(INTR.cy))
    assert depth[centre_px[1], centre_px[0]] == round(1000 * LEAF[0][2])
    # The simulated arm would call going straight in a collision (it reaches 4 cm into the gripper).
    T_bc = default_T_base_camera()
    book = _book(None)
    t = book.targets[0]
    h_base = T_bc[:3, :3] @ HIDDEN[0] + T_bc[:3, 3]
    depth_m = gripper_intrusion_m(
        t.T_base_grasp, t.centre_m, t.radius_m, h_base[None], [HIDDEN[1]], ArmSpec()
    )
    assert depth_m[0] > 0.015
    # Against the tracked fruit alone (the tracker never saw the hidden one) A goes ...
    assert _book(None).next_target(0.1).target_id == 7
    # ... against what the camera saw it is blocked, counted, never chosen.
    book = _book(_map_of(depth))
    assert book.next_target(0.1) is None
    assert book.targets[0].blocked and book.blocked_skips == 1
    assert book.next_target(0.2) is None and book.blocked_skips == 1  # counted once while blocked


def test_a_clear_fruit_is_not_blocked_by_its_own_surface_or_the_canopy_behind():
    book = _book(_map_of(_render([A], [])))
    t = book.next_target(0.1)
    assert t is not None and t.target_id == 7 and book.blocked_skips == 0


def test_a_picked_fruit_leaves_the_map_and_old_frames_decay_as_the_platform_moves():
    occ = _map_of(_render([A, HIDDEN], [LEAF]))
    c_base = default_T_base_camera()[:3, :3] @ HIDDEN[0] + default_T_base_camera()[:3, 3]
    assert len(occ.near(c_base, 0.0, 0.06))
    occ.clear_sphere(c_base, HIDDEN[1])
    assert not len(occ.near(c_base, 0.0, HIDDEN[1]))
    occ.add(np.zeros((0, 3)), np.array([0.0, 1.0, 1.0]))  # the camera is 1 m along the row
    assert len(occ.frames) == 1 and not len(occ.occupied())


def test_corridor_points_in_counts_only_points_inside_the_gripper_path():
    T = np.eye(4)  # approach along +x to a fruit at the origin... grasp position 3 cm in front of it
    T[:3, 3] = [-0.03, 0.0, 0.0]
    spec = ArmSpec()
    pts = np.array(
        [
            [-0.10, 0.0, 0.0],  # on the axis, in front: inside
            [-0.10, 0.049, 0.0],  # inside, but within 12 mm of the wall: brushed
            [-0.10, 0.2, 0.0],  # beside
            [-0.30, 0.0, 0.0],  # before the stand-off
        ]
    )
    assert corridor_points_in(T, np.zeros(3), 0.04, pts, spec, 0.012) == 1
