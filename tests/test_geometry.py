"""The one definition of the grasp geometry (services.runtime.geometry)."""

import numpy as np

from services.runtime import geometry as g


def test_head_on_approach_is_zero_angles_and_x_along_the_viewing_axis():
    theta, phi = g.approach_angles(np.array([0.0, 0.0, 0.96]), np.array([0.0, 0.0, 1.0]))
    assert abs(theta) < 1e-12 and abs(phi) < 1e-12
    T = g.T_camera_grasp(np.array([0.0, 0.0, 0.96]), 0.0, 0.0)
    assert np.allclose(T[:3, 0], [0, 0, 1])  # gripper x = optical z


def test_angles_and_direction_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(100):
        theta, phi = rng.uniform(-np.pi / 4, np.pi / 4, 2)
        d = g.approach_direction_optical(theta, phi)
        t2, p2 = g.approach_angles(np.zeros(3), d)
        assert np.isclose(t2, theta) and np.isclose(p2, phi)
        T = g.T_camera_grasp(np.zeros(3), theta, phi)
        assert np.allclose(T[:3, 0], d) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


def test_positive_theta_turns_left_and_positive_phi_points_down():
    # theta about body z (up): positive -> the approach leans to body +y (left) = optical -x.
    assert g.approach_direction_optical(0.3, 0.0)[0] < 0
    # phi about body y: positive -> d_z(body) = -sin(phi) < 0, i.e. downwards = optical +y.
    assert g.approach_direction_optical(0.0, 0.3)[1] > 0


def test_orientation_error_and_aabb_iou():
    assert np.isclose(g.orientation_error_deg(0.0, 0.0, np.radians(5), 0.0), 5.0)
    c = np.array([0.1, 0.0, 1.0])
    assert np.isclose(g.sphere_aabb_iou(c, 0.04, c, 0.04), 1.0)
    # Same centre, radius 0.04 vs 0.05: (0.08^3) / (0.1^3).
    assert np.isclose(g.sphere_aabb_iou(c, 0.04, c, 0.05), 0.512)
    assert g.sphere_aabb_iou(c, 0.04, c + np.array([1.0, 0, 0]), 0.04) == 0.0
    # Shifted by half a box along x: overlap is half of one box.
    iou = g.sphere_aabb_iou(c, 0.04, c + np.array([0.04, 0, 0]), 0.04)
    assert np.isclose(iou, 0.5 / 1.5)


def test_default_mounting_looks_along_base_x():
    T = g.default_T_base_camera(1.0)
    p_base = T @ np.array([0.0, 0.0, 0.8, 1.0])  # 0.8 m in front of the camera
    assert np.allclose(p_base[:3], [0.8, 0.0, 1.0])
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, -1, 0])  # optical x (right) = base -y
