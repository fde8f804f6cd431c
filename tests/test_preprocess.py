"""Pre-processing: mask+depth -> points, outlier rejection, voxels, the 200-point rule, reject reasons."""

from __future__ import annotations

import numpy as np
import pytest

from services.cloud_processing.preprocess import (
    PreprocessConfig,
    filter_and_downsample,
    points_from_mask,
    preprocess_fruit,
    reject_outliers,
)
from tests.clouds import sphere_cap


def test_points_from_mask_backprojects_with_intrinsics():
    depth = np.zeros((4, 6), np.uint16)
    mask = np.zeros((4, 6), bool)
    depth[1, 2], mask[1, 2] = 1500, True
    depth[3, 5], mask[3, 5] = 0, True  # no reading: dropped
    depth[0, 0] = 900  # not in the mask: dropped
    pts = points_from_mask(mask, depth, fx=500.0, fy=400.0, cx=3.0, cy=2.0)
    assert pts.dtype == np.float32 and pts.shape == (1, 3)
    np.testing.assert_allclose(pts[0], [(2 - 3.0) * 1.5 / 500.0, (1 - 2.0) * 1.5 / 400.0, 1.5], rtol=1e-6)


def test_points_from_mask_rejects_shape_mismatch():
    with pytest.raises(ValueError, match="share"):
        points_from_mask(np.ones((3, 3), bool), np.ones((4, 3), np.uint16), 1, 1, 0, 0)


def test_preprocess_removes_outliers_and_returns_200_points():
    rng = np.random.default_rng(0)
    cap = sphere_cap([0.05, -0.02, 0.8], 0.04, 3000, rng)
    far = np.array([[0.5, 0.5, 1.5], [-0.4, 0.3, 0.5], [0.05, -0.02, 2.5]], np.float32)
    res = preprocess_fruit(np.concatenate([cap, far]), PreprocessConfig(), np.random.default_rng(1))
    assert res.reject_reason is None
    assert res.points.shape == (200, 3) and res.points.dtype == np.float32
    assert res.n_raw == 3003 and res.n_filtered <= 3000 and res.n_voxel >= 200
    assert np.linalg.norm(res.points - [0.05, -0.02, 0.8], axis=1).max() < 0.045
    np.testing.assert_allclose(res.centre, res.points.mean(axis=0), atol=1e-6)
    assert len(np.unique(res.points, axis=0)) == 200  # picked without replacement


def test_preprocess_is_seeded():
    cap = sphere_cap([0, 0, 0.7], 0.045, 3000, np.random.default_rng(0))
    a = preprocess_fruit(cap, PreprocessConfig(), np.random.default_rng(5)).points
    b = preprocess_fruit(cap, PreprocessConfig(), np.random.default_rng(5)).points
    c = preprocess_fruit(cap, PreprocessConfig(), np.random.default_rng(6)).points
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_voxel_downsampling_merges_points_in_one_voxel():
    rng = np.random.default_rng(0)
    cap = sphere_cap([0, 0, 0.7], 0.045, 3000, rng)
    res = filter_and_downsample(cap, PreprocessConfig())
    # 3000 points on a 4.5 cm cap at 3 mm: well under 3000 voxels, and no two closer than a voxel allows.
    assert 200 <= res.n_voxel < 1500
    coarse = filter_and_downsample(cap, PreprocessConfig(voxel_size_m=0.01, n_points=10, min_points=10))
    assert coarse.n_voxel < res.n_voxel


@pytest.mark.parametrize(
    ("points", "reason"),
    [
        (np.zeros((0, 3), np.float32), "no_depth"),
        (np.full((50, 3), np.nan, np.float32), "non_finite"),
        (np.tile(np.float32([0, 0, 5.0]), (300, 1)), "no_depth"),  # beyond max_depth_m
    ],
)
def test_reject_reasons(points, reason):
    res = preprocess_fruit(points, PreprocessConfig(), np.random.default_rng(0))
    assert res.points is None and res.reject_reason == reason


def test_too_few_points_after_voxels_is_rejected():
    rng = np.random.default_rng(0)
    small = sphere_cap([0, 0, 0.7], 0.012, 3000, rng)  # a 1.2 cm cap holds < 200 voxels of 3 mm
    res = preprocess_fruit(small, PreprocessConfig(), rng)
    assert res.points is None and res.reject_reason == "too_few_points"
    assert 0 < res.n_voxel < 200 and np.isfinite(res.centre).all()


def test_non_finite_points_are_dropped_not_fatal():
    rng = np.random.default_rng(0)
    cap = sphere_cap([0, 0, 0.6], 0.045, 3000, rng)
    cap[:10] = np.nan
    res = preprocess_fruit(cap, PreprocessConfig(), rng)
    assert res.reject_reason is None and np.isfinite(res.points).all()


def test_reject_outliers_repeats_passes():
    rng = np.random.default_rng(0)
    core = rng.normal(scale=0.01, size=(500, 3))
    mid = np.array([[0.06, 0, 0]] * 30)  # survives pass 1 (the far point inflates the mean), not later
    far = np.array([[5.0, 0, 0]])
    pts = np.concatenate([core, mid, far])
    one = reject_outliers(pts, 2.0, 1)
    three = reject_outliers(pts, 2.0, 3)
    assert len(three) <= len(one) < len(pts)
    assert np.abs(three).max() < 0.06


def test_config_validation():
    with pytest.raises(ValueError, match="n_points"):
        PreprocessConfig(n_points=300, min_points=200)


def test_distorted_pixels_are_undistorted_before_back_projection():
    """A plane 0.8 m ahead seen through a strong lens: the back-projected points are the rays whose
    forward projection (OpenCV's model, ``cv2.projectPoints``) lands on the pixels, times the depth."""
    import cv2

    fx = fy = 600.0
    cx, cy, w, h = 320.0, 240.0, 640, 480
    dist = np.array([-0.28, 0.09, 0.001, -0.0015, -0.012])
    depth = np.zeros((h, w), np.uint16)
    depth[::8, ::8] = 800
    pts = points_from_mask(depth > 0, depth, fx, fy, cx, cy, dist, "plumb_bob")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    pix, _ = cv2.projectPoints(pts.astype(np.float64), np.zeros(3), np.zeros(3), K, dist)
    v, u = np.nonzero(depth)
    assert np.abs(pix.reshape(-1, 2) - np.stack([u, v], axis=1)).max() < 0.01  # px
    assert np.allclose(pts[:, 2], 0.8)
    naive = points_from_mask(depth > 0, depth, fx, fy, cx, cy)  # the lens ignored: cm off at the edges
    assert np.abs(naive - pts).max() > 0.02
    same = points_from_mask(depth > 0, depth, fx, fy, cx, cy, np.zeros(5))  # no distortion: as before
    assert np.array_equal(same, naive)


def test_inverse_brown_conrady_maps_distorted_to_undistorted_directly():
    """RealSense's colour model: librealsense deprojects by applying the polynomial to the pixel's
    normalised coordinates (rsutil.h, rs2_deproject_pixel_to_point)."""
    k1, k2, p1, p2, k3 = 0.1, -0.05, 0.002, -0.001, 0.01
    fx, fy, cx, cy = 500.0, 510.0, 100.0, 80.0
    depth = np.zeros((200, 200), np.uint16)
    depth[150, 180] = 1000
    pts = points_from_mask(
        depth > 0, depth, fx, fy, cx, cy, np.array([k1, k2, p1, p2, k3]), "inverse_brown_conrady"
    )
    x, y = (180 - cx) / fx, (150 - cy) / fy
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    ux = x * f + 2 * p1 * x * f * y * f + p2 * (r2 + 2 * x * f * x * f)
    uy = y * f + 2 * p2 * x * f * y * f + p1 * (r2 + 2 * y * f * y * f)
    assert np.allclose(pts[0], [ux, uy, 1.0], atol=1e-6)


def test_an_unknown_lens_model_is_refused_when_decoded():
    from proto.v1 import messages as m

    intr = m.CameraIntrinsics(fx=1, fy=1, cx=0, cy=0, width=4, height=4, distortion_model="fisheye_x")
    with pytest.raises(ValueError, match="distortion_model"):
        intr.check()


def test_mask_erode_px_drops_the_rim_before_back_projection():
    from services.cloud_processing.preprocess import erode_mask

    mask = np.zeros((9, 9), bool)
    mask[2:7, 2:7] = True  # 5 x 5
    assert erode_mask(mask, 0).sum() == 25
    assert erode_mask(mask, 1).sum() == 9  # the 3 x 3 interior
    assert not erode_mask(mask, 3).any()
