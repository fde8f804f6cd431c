"""Grasp estimators: RANSAC and Hough on hand-made sphere caps, PointNet decoding, the factory, scoring."""

from __future__ import annotations

import numpy as np
import pytest

from services.grasp_estimation.estimators import (
    GRASP_METHODS,
    PointNetConfig,
    decode_pointnet,
    make_estimator,
)
from services.offline.grasp.evaluate import iou3d, score_estimate
from services.runtime import geometry
from tests.clouds import sphere_cap


def cap_batch(n_fruits, rng, noise=0.0):
    centres = np.stack(
        [rng.uniform(-0.2, 0.2, n_fruits), rng.uniform(-0.2, 0.2, n_fruits), rng.uniform(0.6, 1.2, n_fruits)],
        1,
    )
    radii = rng.uniform(0.03, 0.05, n_fruits)
    pts = np.stack([sphere_cap(c, r, 200, rng, noise) for c, r in zip(centres, radii)])
    return pts, centres, radii


@pytest.mark.parametrize("method", ["ransac", "hough"])
def test_baselines_fit_clean_caps(method):
    rng = np.random.default_rng(0)
    pts, centres, radii = cap_batch(4, rng)
    g = make_estimator(method).estimate(pts)
    tol = 0.0015 if method == "ransac" else 0.004
    assert g.method == method and g.valid.all() and g.reason == [None] * 4
    assert np.abs(g.radius_m - radii).max() < tol
    assert np.linalg.norm(g.centre_m - centres, axis=1).max() < tol
    assert (iou3d(g.centre_m, g.radius_m, centres, radii) > (0.9 if method == "ransac" else 0.75)).all()
    # Orientation: from the visible centre (cloud mean) to the fitted centre, per geometry.
    np.testing.assert_allclose(g.position_m, pts.mean(axis=1), atol=1e-6)
    th, ph = geometry.approach_angles(g.position_m, g.centre_m)
    np.testing.assert_allclose(g.theta_rad, np.clip(th, -np.pi / 4, np.pi / 4), atol=1e-5)
    np.testing.assert_allclose(g.phi_rad, np.clip(ph, -np.pi / 4, np.pi / 4), atol=1e-5)
    np.testing.assert_allclose(
        g.T_camera_grasp[1], geometry.T_camera_grasp(g.position_m[1], g.theta_rad[1], g.phi_rad[1]), atol=1e-6
    )


def test_baselines_shapes_and_dtypes():
    rng = np.random.default_rng(1)
    pts, _, _ = cap_batch(3, rng)
    for method in ("ransac", "hough"):
        g = make_estimator(method).estimate(pts)
        assert g.centre_m.shape == (3, 3) and g.centre_m.dtype == np.float32
        assert g.radius_m.shape == (3,) and g.theta_rad.shape == (3,) and g.phi_rad.shape == (3,)
        assert g.T_camera_grasp.shape == (3, 4, 4) and g.T_camera_grasp.dtype == np.float64
        assert g.valid.dtype == bool and len(g.reason) == 3
        empty = make_estimator(method).estimate(np.zeros((0, 200, 3), np.float32))
        assert len(empty) == 0


def test_ransac_resists_outliers():
    rng = np.random.default_rng(2)
    pts, _, radii = cap_batch(3, rng, noise=0.001)
    n_out = 10  # 5 %
    for i in range(3):
        pts[i, :n_out] = pts[i].mean(axis=0) + rng.uniform(-0.06, 0.06, (n_out, 3))
    g = make_estimator("ransac").estimate(pts)
    assert np.abs(g.radius_m - radii).max() < 0.003


def test_radius_bounds_fail_cleanly():
    rng = np.random.default_rng(3)
    pts = np.stack([sphere_cap([0, 0, 0.8], 0.04, 200, rng)])
    g = make_estimator("ransac", min_radius_m=0.1, max_radius_m=0.2).estimate(pts)
    assert not g.valid[0] and g.reason[0] == "fit_failed"


def test_decode_pointnet_units_and_radius_filter():
    S = 0.05
    unit = np.array(
        [[0.2, -0.1, 0.6, 0.8, 0.5, -0.25], [0.0, 0.0, 0.5, 0.2, 0.0, 0.0], [np.nan, 0, 0, 0.8, 0, 0]],
        np.float32,
    )
    cloud_centre = np.array([[0.1, 0.0, 0.9], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], np.float32)
    g = decode_pointnet(unit, cloud_centre, S, PointNetConfig(min_radius_m=0.02))
    np.testing.assert_allclose(g.centre_m[0], [0.1 + 0.01, -0.005, 0.9 + 0.03], atol=1e-6)
    np.testing.assert_allclose(g.radius_m[:2], [0.04, 0.01], atol=1e-7)
    np.testing.assert_allclose(
        [g.theta_rad[0], g.phi_rad[0]], [0.5 * np.pi / 4, -0.25 * np.pi / 4], atol=1e-6
    )
    np.testing.assert_allclose(g.position_m, cloud_centre)
    assert g.reason == [None, "radius_below_threshold", "non_finite"]
    assert g.valid.tolist() == [True, False, False]
    np.testing.assert_allclose(
        g.T_camera_grasp[0], geometry.T_camera_grasp(cloud_centre[0], g.theta_rad[0], g.phi_rad[0]), atol=1e-6
    )
    # Orientation from the predicted centre instead of the regressed angles.
    gc = decode_pointnet(unit[:1], cloud_centre[:1], S, PointNetConfig(orientation="centre"))
    th, ph = geometry.approach_angles(cloud_centre[:1], gc.centre_m)
    np.testing.assert_allclose([gc.theta_rad[0], gc.phi_rad[0]], [th[0], ph[0]], atol=1e-5)


def test_factory_errors():
    assert GRASP_METHODS == ("pointnet", "ransac", "hough")
    with pytest.raises(ValueError, match="unknown grasp method"):
        make_estimator("icp")
    with pytest.raises(ValueError, match="unknown field"):
        make_estimator("ransac", radius=3)
    with pytest.raises(ValueError, match="points must be"):
        make_estimator("ransac").estimate(np.zeros((200, 3), np.float32))


def test_pointnet_missing_model_names_the_file(tmp_path):
    from services.runtime.onnx_meta import ModelMetadataError

    with pytest.raises(ModelMetadataError, match=r"nope\.onnx"):
        make_estimator("pointnet", model_path=tmp_path / "nope.onnx")


def test_iou3d_values():
    c = np.zeros((1, 3))
    r = np.array([0.04])
    assert iou3d(c, r, c, r)[0] == pytest.approx(1.0)
    assert iou3d(c, r, c + np.array([0.04, 0, 0]), r)[0] == pytest.approx(1 / 3)
    assert iou3d(c, r, c + np.array([0.2, 0, 0]), r)[0] == 0.0
    assert iou3d(c, r, c, r / 2)[0] == pytest.approx(1 / 8)
    assert iou3d(c, np.array([np.nan]), c, r)[0] == 0.0


def test_score_estimate_shares():
    rng = np.random.default_rng(4)
    pts, centres, radii = cap_batch(3, rng)
    g = make_estimator("ransac").estimate(pts)
    th, ph = geometry.approach_angles(pts.mean(axis=1), centres)
    s = score_estimate(g, centres, radii, th, ph)
    assert s["n"] == 3 and s["share_iou_ge_0.75"] == 1.0 and s["share_error_le_8deg"] == 1.0
    assert 0.9 < s["iou3d"] <= 1.0 and s["orientation_error_deg"] < 3.0
    bad = score_estimate(g, centres + 0.1, radii, th + 0.5, ph)
    assert bad["iou3d"] == 0.0 and bad["share_error_le_8deg"] == 0.0


def test_refinement_pulls_a_nearby_sphere_onto_the_cap_and_ignores_clutter():
    from services.grasp_estimation.estimators import refine_spheres

    rng = np.random.default_rng(5)
    pts, centres, radii = cap_batch(5, rng, noise=0.001)
    pts[:, :20] = pts[:, :20] - np.array([0, 0, 0.03], np.float32)  # a "leaf" 3 cm in front: 10 % of points
    start_c = centres + rng.uniform(-0.004, 0.004, centres.shape)
    start_r = radii + rng.uniform(-0.003, 0.003, radii.shape)
    c, r = refine_spheres(pts, start_c, start_r, PointNetConfig())
    assert (
        np.linalg.norm(c - centres, axis=1).max() < 0.0015 < np.linalg.norm(start_c - centres, axis=1).max()
    )
    assert np.abs(r - radii).max() < 0.0015
    # A start too far off to trust is kept as it is.
    far = centres + np.array([0, 0, 0.05])
    far_c, _ = refine_spheres(pts, far, radii, PointNetConfig())
    np.testing.assert_allclose(far_c, far)


def test_roll_tta_undoes_its_rotations():
    from services.grasp_estimation.estimators import _combine_rolls, _roll_rotations

    lim = np.pi / 4
    base = np.array([[0.1, -0.2, 0.5, 0.8, 0.1, -0.2], [0.0, 0.05, 0.4, 0.7, -0.3, 0.05]])
    rolls = _roll_rotations(4)
    d = geometry.approach_direction_optical(base[:, 4] * lim, base[:, 5] * lim)
    per_roll = []
    for R in rolls:  # what an exactly roll-equivariant network would answer on each rolled input
        dk = d @ R.T
        th, ph = geometry.approach_angles(np.zeros_like(dk), dk)
        per_roll.append(
            np.concatenate([base[:, :3] @ R.T, base[:, 3:4], th[:, None] / lim, ph[:, None] / lim], 1)
        )
    np.testing.assert_allclose(_combine_rolls(np.stack(per_roll), rolls), base, atol=1e-6)


def test_refinement_keeps_the_start_on_very_noisy_clouds():
    from services.grasp_estimation.estimators import refine_spheres

    rng = np.random.default_rng(6)
    pts, centres, radii = cap_batch(3, rng, noise=0.012)
    start = centres + 0.002
    c, r = refine_spheres(pts, start, radii, PointNetConfig())
    np.testing.assert_allclose(c, start)
    np.testing.assert_allclose(r, radii)


def test_support_check_takes_the_fruit_out_of_a_cloud_spilling_onto_its_neighbour():
    """A mask over two touching apples (2/3 of the points on A): the cloud mean lies between them. The
    support check finds A's sphere and puts the grasp position at the mean of A's visible points."""
    from services.grasp_estimation.support import SupportChecked

    rng = np.random.default_rng(3)
    ca, cb, r = np.array([0.0, 0.0, 1.0]), np.array([0.08, 0.0, 1.0]), 0.04
    a, b = sphere_cap(ca, r, 134, rng, 0.0005), sphere_cap(cb, r, 66, rng, 0.0005)
    pts = np.concatenate([a, b])[None]
    plain = make_estimator("ransac").estimate(pts)
    assert np.linalg.norm(plain.position_m[0] - a.mean(axis=0)) > 0.015  # the whole cloud's mean
    est = SupportChecked(make_estimator("ransac"))
    g = est.estimate(pts)
    assert g.valid[0]
    assert np.linalg.norm(g.centre_m[0] - ca) < 0.003 and abs(g.radius_m[0] - r) < 0.003
    assert np.linalg.norm(g.position_m[0] - a.mean(axis=0)) < 0.003
    np.testing.assert_allclose(g.T_camera_grasp[0][:3, 3], g.position_m[0], atol=1e-6)
    # The approach runs from the grasp position to the centre.
    d = g.T_camera_grasp[0][:3, 0]
    want = (ca - g.position_m[0]) / np.linalg.norm(ca - g.position_m[0])
    assert np.degrees(np.arccos(np.clip(d @ want, -1, 1))) < 3


def test_support_check_keeps_a_good_sphere_and_leaves_invalid_rows():
    from services.grasp_estimation.support import SupportChecked

    rng = np.random.default_rng(4)
    pts, centres, _ = cap_batch(3, rng, noise=0.0005)
    pts = np.concatenate([pts, np.full((1, 200, 3), 0.001, np.float32)])  # a degenerate cloud: invalid
    inner = make_estimator("ransac")
    before = make_estimator("ransac").estimate(pts)
    g = SupportChecked(inner).estimate(pts)
    assert not g.valid[3] and g.reason[3] == before.reason[3]
    assert np.linalg.norm(g.centre_m[:3] - centres, axis=1).max() < 0.002
    # A clean cap: every point is an inlier, so the position stays the cloud mean.
    np.testing.assert_allclose(g.position_m[:3], pts[:3].mean(axis=1), atol=1e-3)
