"""Pure cores of the closed loop: the persistent tree, fruit tracking, the target book, pick judging."""

from __future__ import annotations

import numpy as np
import pytest

from proto.v1 import messages as m
from services.arm_controller.judge import judge_pick
from services.pose_consumer.config import PoseChecks
from services.pose_consumer.core import TargetBook, view_pose
from services.pose_consumer.tracking import FruitTracker
from services.runtime.geometry import default_T_base_camera


# -- tracking ------------------------------------------------------------------------------------
def _fruits(n: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < n:  # at least 8 cm apart, like apples of 3-5 cm radius
        p = rng.uniform([0.6, -0.5, 0.6], [1.3, 0.5, 1.5])
        if all(np.linalg.norm(p - q) > 0.08 for q in out):
            out.append(p)
    return np.array(out)


def grasp_of(c_base: np.ndarray, r: float) -> tuple[np.ndarray, m.Grasp]:
    """T_base_grasp at the visible cap of a fruit at ``c_base`` (base frame), approached along +x, and the
    Grasp message the default camera would carry for it."""
    T_base_camera = default_T_base_camera()
    T = np.eye(4)
    T[:3, 3] = c_base - np.array([0.7 * r, 0.0, 0.0])
    T_camera_base = np.linalg.inv(T_base_camera)
    T_cg = T_camera_base @ T
    c_cam = T_camera_base[:3, :3] @ c_base + T_camera_base[:3, 3]
    g = m.Grasp(
        detection_index=0,
        centre_m=c_cam.astype(np.float32),
        radius_m=r,
        position_m=T_cg[:3, 3].astype(np.float32),
        T_camera_grasp=T_cg,
    )
    return T, g


def test_ids_stable_under_noise_and_shuffled_order():
    truth = _fruits()
    tr = FruitTracker(max_missed=3, confirm_hits=2)
    rng = np.random.default_rng(1)
    assert not tr.update(truth + rng.normal(0, 0.005, truth.shape)).any()  # tentative: no ids yet
    first = tr.update(truth + rng.normal(0, 0.005, truth.shape))
    assert len(set(first)) == len(truth) and 0 not in first
    for _ in range(30):
        order = rng.permutation(len(truth))
        ids = tr.update(truth[order] + rng.normal(0, 0.005, truth.shape))
        assert list(ids) == list(first[order])
    assert tr.n_counted == len(truth)


@pytest.mark.parametrize("k", [1, 3])
def test_occlusion_for_k_frames_keeps_the_id(k):
    truth = _fruits(4)
    tr = FruitTracker(max_missed=3, confirm_hits=2)
    tr.update(truth)
    ids = tr.update(truth)
    for _ in range(k):  # fruit 0 hidden
        assert list(tr.update(truth[1:])) == list(ids[1:])
    assert list(tr.update(truth)) == list(ids)
    assert tr.n_counted == 4


def test_longer_occlusion_ends_the_track_and_a_new_fruit_gets_a_new_id():
    truth = _fruits(3)
    tr = FruitTracker(max_missed=2, confirm_hits=2)
    tr.update(truth)
    ids = tr.update(truth)
    for _ in range(3):
        tr.update(truth[1:])
    tr.update(truth)
    again = tr.update(truth)
    assert again[0] not in ids and list(again[1:]) == list(ids[1:])
    new = np.vstack([truth, [[1.6, 0.8, 1.9]]])
    tr.update(new)
    more = tr.update(new)
    assert more[3] not in set(ids) | set(again)


def test_single_sighting_is_not_counted():
    tr = FruitTracker(confirm_hits=2)
    tr.update(_fruits(3))
    assert tr.n_counted == 0
    tr.update(_fruits(3))
    assert tr.n_counted == 3


# -- target book ---------------------------------------------------------------------------------
def _T(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def test_book_never_resends_a_fruit_in_flight_or_picked_whatever_its_id():
    book = TargetBook(PoseChecks(min_views=1), max_queue=8)
    assert book.offer(1, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 0) is None
    t = book.next_target(0.1)
    book.send(t)
    assert book.offer(1, _T([1.0, 0.0, 1.0]), 0.04, 0.2, 0) == "duplicate"
    assert book.offer(7, _T([1.01, 0.0, 1.0]), 0.04, 0.2, 0) == "duplicate"  # same place, new id
    assert book.next_target(0.3) is None
    book.finish(1, 0.5, picked=True)
    assert book.offer(1, _T([1.0, 0.0, 1.0]), 0.04, 0.6, 0) == "duplicate"
    assert book.offer(9, _T([1.0, 0.02, 1.0]), 0.04, 0.6, 0) == "duplicate"
    assert book.next_target(0.7) is None


def test_book_retries_a_failed_fruit_after_a_new_pose_up_to_max_attempts():
    book = TargetBook(PoseChecks(min_views=1, retry_shift_m=0.0), max_queue=8, max_attempts=2)
    book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 0)
    book.send(book.next_target(0.0))
    book.finish(3, 1.0, picked=False)
    assert book.next_target(1.0) is None  # waits for a pose newer than the failure
    assert book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 1.1, 0) is None
    t = book.next_target(1.1)
    assert t is not None and t.target_id == 3
    book.send(t)
    book.finish(3, 2.0, picked=False)
    assert book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 2.1, 0) == "duplicate"  # given up


def test_a_refusal_by_an_arm_that_did_not_move_is_not_an_attempt():
    """Disarmed (or busy), the arm refused the command: the fruit is ready again at once, with its views
    and its pose, and its attempts are what they were; a failed pick, by contrast, waits for new views at
    a new pose."""
    book = TargetBook(PoseChecks(min_views=1), max_queue=8, max_attempts=1)
    book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 0)
    for _ in range(5):  # refused five times: still the same fruit, still its first attempt
        t = book.next_target(0.1)
        assert t is not None and t.target_id == 3
        book.send(t)
        assert t.attempts == 1
        book.refused(3)
        assert t.state == "queued" and t.attempts == 0 and not t.failed_at
    book.send(book.next_target(0.1))
    book.finish(3, 0.2, picked=False)  # the one attempt it had: given up
    assert book.next_target(0.3) is None


def test_book_takes_the_nearest_fresh_fruit():
    book = TargetBook(PoseChecks(min_views=1), max_queue=8)
    book.offer(1, _T([1.5, 0.0, 1.0]), 0.04, 0.0, 0)
    book.offer(2, _T([0.8, 0.0, 1.0]), 0.04, 0.0, 0)
    assert book.next_target(0.1).target_id == 2


def test_book_picks_from_the_median_of_recent_views_and_waits_for_steady_fits():
    book = TargetBook(PoseChecks(min_views=3, max_spread_m=0.01, pose_window=8), max_queue=8)
    rng = np.random.default_rng(0)
    true = np.array([1.0, 0.0, 1.0])
    for k in range(2):
        book.offer(5, _T(true + rng.normal(0, 0.003, 3)), 0.04, 0.1 * k, 0)
    assert book.next_target(0.15) is None  # two views: not yet
    book.offer(5, _T(np.add(true, [0.0, 0.05, 0.0])), 0.03, 0.2, 0)  # a half-visible fit 5 cm off
    for k in range(3, 6):
        book.offer(5, _T(true + rng.normal(0, 0.003, 3)), 0.04, 0.1 * k, 0)
    t = book.next_target(0.55)
    assert t is not None and t.radius_m == 0.04
    assert np.linalg.norm(t.T_base_grasp[:3, 3] - true) < 0.005  # the jump barely moved it
    # A fruit whose fits jump about from frame to frame is not picked.
    for k in range(6):
        book.offer(6, _T([1.0, 0.4 + 0.025 * (k % 2), 1.0]), 0.04, 0.1 * k, 0)
    assert book.targets[-1].target_id == 6 and not book.targets[-1].steady(3, 0.01)


def _grasp_msg(centre_cam, position_cam, r=0.04):
    T_cg = np.eye(4)
    T_cg[:3, 3] = position_cam
    return m.Grasp(
        detection_index=0,
        centre_m=np.asarray(centre_cam, np.float32),
        radius_m=r,
        position_m=np.asarray(position_cam, np.float32),
        T_camera_grasp=T_cg,
    )


def test_a_grasp_position_outside_its_own_sphere_is_replaced_by_the_visible_cap_centre():
    T_base_camera = default_T_base_camera()
    c_cam = np.array([0.0, 0.0, 1.0])  # 1 m ahead of the camera (optical z)
    # A whole cap: the cloud mean 2/3 r in front of the centre is kept.
    g = _grasp_msg(c_cam, c_cam - [0, 0, 0.027])
    T, replaced = view_pose(g, T_base_camera @ g.T_camera_grasp, PoseChecks())
    assert not replaced and np.allclose(T, T_base_camera @ g.T_camera_grasp)
    # A leaf in front pulled the mean 4.5 cm towards the camera, outside the sphere: replaced.
    g = _grasp_msg(c_cam, c_cam - [0.005, 0, 0.045])
    T, replaced = view_pose(g, T_base_camera @ g.T_camera_grasp, PoseChecks())
    c_base = T_base_camera[:3, :3] @ c_cam + T_base_camera[:3, 3]
    assert replaced
    want = c_base - 0.66 * 0.04 * (c_base - T_base_camera[:3, 3]) / np.linalg.norm(
        c_base - T_base_camera[:3, 3]
    )
    assert np.allclose(T[:3, 3], want)
    book = TargetBook(PoseChecks(min_views=1), max_queue=4)
    book.offer(1, T_base_camera @ g.T_camera_grasp, 0.04, 0.0, 0, grasp=g)
    assert np.allclose(book.next_target(0.1).T_base_grasp[:3, 3], want) and book.replaced_positions == 1


# -- judging a simulated pick --------------------------------------------------------------------
def _apple(apple_id=4, centre=(1.0, 0.0, 1.0), r=0.04):
    c = np.asarray(centre, float)
    return m.TrueApple(
        apple_id=apple_id,
        centre_m=c,
        radius_m=r,
        grasp_position_m=c - np.array([r * 0.7, 0.0, 0.0]),
        approach=np.array([1.0, 0.0, 0.0]),
        visible_fraction=0.8,
        n_visible_px=1000,
    )


def _grasp(p, yaw_deg=0.0) -> np.ndarray:
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


@pytest.mark.parametrize(
    ("offset", "yaw_deg", "reason"),
    [
        ((0.0, 0.0, 0.0), 0.0, None),
        ((0.0, 0.012, 0.0), 15.0, None),
        ((0.0, 0.02, 0.0), 0.0, "position_off"),
        ((0.0, 0.0, 0.0), 25.0, "approach_off"),
        ((0.0, 0.3, 0.0), 0.0, "no_fruit"),
    ],
)
def test_judge_pick(offset, yaw_deg, reason):
    a = _apple()
    got, apple_id = judge_pick(
        _grasp(a.grasp_position_m + offset, yaw_deg),
        [a, _apple(5, (1.0, 0.5, 1.0))],
        0.015,
        np.deg2rad(20),
        0.03,
    )
    assert got == reason
    assert apple_id == (None if reason == "no_fruit" else 4)


# -- the persistent tree ---------------------------------------------------------------------------
def test_tree_renders_like_a_frame_and_keeps_apples_in_the_base_frame():
    from services.camera_ingest.config import SyntheticSourceConfig
    from services.camera_ingest.sources import synthetic_scene
    from services.orchard_sim import render_frame
    from services.orchard_sim.tree import jitter_pose, make_tree, render_tree

    cfg = synthetic_scene(SyntheticSourceConfig(width=160, height=120))
    T0 = default_T_base_camera()
    tree = make_tree(cfg, 5, T0)
    ref = render_frame(cfg, 5)
    f = render_tree(tree, T0, cfg, np.random.default_rng(0))
    assert np.array_equal(ref.instance_ids, f.instance_ids)
    rng = np.random.default_rng(1)
    T = jitter_pose(T0, rng, 0.003, 0.002)
    g = render_tree(tree, T, cfg, rng)
    for a, b in zip(f.apples, g.apples):  # the same apples, seen from a shaken camera
        ca = T0[:3, :3] @ a.centre_m + T0[:3, 3]
        cb = T[:3, :3] @ b.centre_m + T[:3, 3]
        assert np.allclose(ca, cb, atol=1e-9)
    victim = int(tree.apple_ids[0])
    assert tree.nearest(tree.centres_m[0], 0.0) == victim
    assert tree.nearest(tree.centres_m[0] + [0.0, 0.0, 5.0], 0.03) is None
    assert tree.remove(victim) and not tree.remove(victim)
    assert len(render_tree(tree, T0, cfg, rng).apples) == len(ref.apples) - 1


def test_platform_schedule():
    from services.orchard_sim.tree import Platform

    p = Platform(speed_m_s=0.5, spacing_m=2.0, dwell_s=10.0, n_stations=3)
    assert p.at(5.0) == (0.0, 0)
    y, s = p.at(12.0)
    assert s == -1 and y == pytest.approx(1.0)
    assert p.at(15.0) == (2.0, 1)
    assert p.at(100.0) == (4.0, 2)
    assert Platform().at(50.0) == (0.0, 0)


def test_book_retries_only_from_a_pose_that_moved_away_from_the_failed_one():
    book = TargetBook(PoseChecks(min_views=1, retry_shift_m=0.01), max_queue=8, max_attempts=3)
    book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 0)
    book.send(book.next_target(0.0))
    book.finish(3, 1.0, picked=False)
    book.offer(3, _T([1.0, 0.003, 1.0]), 0.04, 1.1, 0)  # the same estimate, 3 mm away
    assert book.next_target(1.1) is None
    book.offer(3, _T([1.0, 0.02, 1.0]), 0.04, 1.2, 0)  # a new view moved it 2 cm
    book.offer(3, _T([1.0, 0.02, 1.0]), 0.04, 1.3, 0)
    t = book.next_target(1.3)
    assert t is not None and t.T_base_grasp[1, 3] == pytest.approx(0.02)


def test_a_grasp_that_did_not_detach_is_retried_from_the_same_pose():
    """``detach_failed``: the pose was right (the stem held); the same estimate goes again. Before, the
    retry waited for the pose to move 1 cm, which a well-estimated fruit's never does (``not_sent``)."""
    book = TargetBook(PoseChecks(min_views=1, retry_shift_m=0.01), max_queue=8, max_attempts=3)
    book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 0)
    book.send(book.next_target(0.0))
    book.finish(3, 1.0, picked=False, reason="detach_failed")
    book.offer(3, _T([1.0, 0.001, 1.0]), 0.04, 1.1, 0)  # the same estimate
    t = book.next_target(1.1)
    assert t is not None and t.target_id == 3 and t.attempts == 1
    book.send(t)
    book.finish(3, 2.0, picked=False, reason="position_off")  # a pose that was off must move
    book.offer(3, _T([1.0, 0.002, 1.0]), 0.04, 2.1, 0)
    assert book.next_target(2.1) is None


def test_book_does_not_retry_a_pick_that_found_no_fruit():
    book = TargetBook(PoseChecks(min_views=1), max_queue=8, max_attempts=3)
    book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 0)
    book.send(book.next_target(0.0))
    book.finish(3, 1.0, picked=False, retry=False)
    assert book.offer(3, _T([1.0, 0.0, 1.0]), 0.04, 1.1, 0) == "duplicate"


def test_a_picked_fruits_neighbours_need_views_captured_after_the_pick():
    book = TargetBook(PoseChecks(min_views=1), max_queue=8)
    book.offer(1, _T([1.0, 0.0, 1.0]), 0.04, 0.0, 100)
    book.offer(2, _T([1.0, 0.08, 1.0]), 0.04, 0.0, 100)  # its touching neighbour
    book.offer(3, _T([1.0, 0.5, 1.0]), 0.04, 0.0, 100)  # far away
    t = book.next_target(0.1)
    assert t.target_id == 1
    book.send(t)
    book.finish(1, 1.0, picked=True, stamp_ns=500)
    assert book.offer(2, _T([1.0, 0.08, 1.0]), 0.04, 1.1, 400) == "before_neighbour_pick"
    book.offer(3, _T([1.0, 0.5, 1.0]), 0.04, 1.1, 400)  # far: its views still count
    assert book.next_target(1.1).target_id == 3  # 2 has no view left
    assert book.offer(2, _T([1.0, 0.08, 1.0]), 0.04, 1.2, 600) is None
    assert {x.target_id for x in book.targets if x.state == "queued" and x.views} == {2, 3}


def test_collision_depth_beside_and_in_front():
    """The open gripper brushes a touching neighbour beside the fruit (it reaches in by the finger
    clearance) and hits one in front of it on the approach."""
    from services.arm_controller.judge import collision_depth
    from services.runtime.gripper import ArmSpec

    GRIPPER = ArmSpec(finger_clearance_m=0.01, standoff_m=0.08)
    a = _apple()  # centre (1, 0, 1), approach +x, grasp position 0.7 r in front
    T = _grasp(a.grasp_position_m)
    beside = _apple(5, (1.0, 0.08, 1.0))  # touching, same depth
    depth, apple_id = collision_depth(T, a, [a, beside], GRIPPER)
    assert apple_id == 5 and depth == pytest.approx(0.01, abs=1e-6)
    front = _apple(6, (0.93, 0.06, 1.0))  # touching, half in front of the target along the approach
    depth, apple_id = collision_depth(T, a, [a, beside, front], GRIPPER)
    assert apple_id == 6 and depth > 0.02
    behind = _apple(7, (1.09, 0.0, 1.0))  # behind the fruit's centre plane: never reached
    assert collision_depth(T, a, [a, behind], GRIPPER) == (0.0, None)


def test_simulated_arm_fails_a_pick_into_a_neighbour_as_collision():
    from services.arm_controller.arm import SimulatedArm
    from services.arm_controller.config import SimArmConfig

    a = _apple()
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0))
    arm.observe_truth([a, _apple(5, (1.0, 0.08, 1.0))])
    assert arm.pick(_grasp(a.grasp_position_m), 0.04).success
    arm.observe_truth([a, _apple(6, (0.93, 0.06, 1.0))])
    r = arm.pick(_grasp(a.grasp_position_m), 0.04)
    assert not r.success and r.reason == "collision"
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0, max_push_m=0.0))  # off
    arm.observe_truth([a, _apple(6, (0.93, 0.06, 1.0))])
    assert arm.pick(_grasp(a.grasp_position_m), 0.04).success


def test_a_fruit_behind_a_neighbour_waits_for_it():
    """Two fruits, B above A and partly in front of it on A's approach (+x): B, farther from the base,
    is picked first, since A's gripper path is blocked by it; once B is picked, A is next."""
    T_base_camera = default_T_base_camera()
    ca = np.array([1.0, 0.0, 1.0])
    cb = np.array([0.95, 0.0, 1.07])

    def grasp_of(c, r=0.04):
        p = c - np.array([0.7 * r, 0.0, 0.0])  # the visible cap, towards the robot
        T = np.eye(4)
        T[:3, 3] = p
        T_cg = np.linalg.inv(T_base_camera) @ T
        c_cam = np.linalg.inv(T_base_camera)[:3, :3] @ c + np.linalg.inv(T_base_camera)[:3, 3]
        return T, m.Grasp(
            detection_index=0,
            centre_m=c_cam.astype(np.float32),
            radius_m=r,
            position_m=T_cg[:3, 3].astype(np.float32),
            T_camera_grasp=T_cg,
        )

    book = TargetBook(PoseChecks(min_views=1), max_queue=4)
    Ta, ga = grasp_of(ca)
    Tb, gb = grasp_of(cb)
    book.offer(1, Ta, 0.04, 0.0, 0, grasp=ga)
    book.offer(2, Tb, 0.04, 0.0, 0, grasp=gb)
    assert np.linalg.norm(Ta[:3, 3]) < np.linalg.norm(Tb[:3, 3])  # nearest-first would take A
    a = next(t for t in book.targets if t.target_id == 1)
    assert book.blocked(a) and not book.blocked(next(t for t in book.targets if t.target_id == 2))
    first = book.next_target(0.1)
    assert first.target_id == 2
    book.send(first)
    book.finish(2, 0.2, picked=True)
    assert not book.blocked(a) and book.next_target(0.3).target_id == 1
    # Without the check the nearer fruit goes first, whatever is in its way.
    book = TargetBook(PoseChecks(min_views=1, max_push_m=0.0), max_queue=4)
    book.offer(1, Ta, 0.04, 0.0, 0, grasp=ga)
    book.offer(2, Tb, 0.04, 0.0, 0, grasp=gb)
    assert book.next_target(0.1).target_id == 1


def test_clear_approach_tilts_past_a_neighbour_by_the_stand_off():
    """A neighbour above the gripper's path in front of the fruit: a tilt of at most max_tilt_deg about
    the grasp position clears it; the position stays."""
    from services.pose_consumer.core import clear_approach

    checks = PoseChecks()
    ca, r = np.array([1.0, 0.0, 1.0]), 0.04
    T = _grasp(ca - [0.7 * r, 0.0, 0.0])
    near = (np.array([[0.9, 0.0, 1.07]]), np.array([0.04]))
    checks0 = PoseChecks(max_tilt_deg=0.0)
    _, depth0 = clear_approach(T, ca, r, *near, checks0)
    assert depth0 > checks.max_push_m  # straight in: blocked
    T2, depth = clear_approach(T, ca, r, *near, checks)
    assert depth <= checks.max_push_m
    assert np.allclose(T2[:3, 3], T[:3, 3])
    tilt = np.degrees(np.arccos(np.clip(T2[:3, 0] @ T[:3, 0], -1, 1)))
    assert 0 < tilt <= checks.max_tilt_deg + 1e-6
    assert T2[2, 0] > 0  # it comes in from below, away from the neighbour (its stand-off lies lower)


def test_a_fruit_blocked_by_a_queued_one_waits_and_is_never_sent_through_it():
    """B (too small a fit to pick yet: not steady) is in A's way: A waits for B and is never sent
    through it (counted blocked once); with ``send_blocked`` (the earlier rule) it goes after
    blocked_hold_s."""
    checks = PoseChecks(min_views=1, max_age_s=10.0)
    book = TargetBook(checks, max_queue=4)
    Ta, ga = grasp_of(np.array([1.0, 0.0, 1.0]), 0.04)
    Tb, gb = grasp_of(np.array([0.95, 0.0, 1.055]), 0.025)  # below min_pick_radius_m: never steady
    book.offer(1, Ta, 0.04, 0.0, 0, grasp=ga)
    book.offer(2, Tb, 0.025, 0.0, 0, grasp=gb)
    a = next(t for t in book.targets if t.target_id == 1)
    assert book.blocked_level(a) == 2
    assert book.next_target(1.0) is None  # holds for B
    assert book.next_target(1.0 + checks.blocked_hold_s - 0.1) is None
    assert book.next_target(1.0 + checks.blocked_hold_s + 0.1) is None
    assert book.blocked_skips == 1 and a.blocked
    old = TargetBook(PoseChecks(min_views=1, max_age_s=10.0, send_blocked=True), max_queue=4)
    old.offer(1, Ta, 0.04, 0.0, 0, grasp=ga)
    old.offer(2, Tb, 0.025, 0.0, 0, grasp=gb)
    assert old.next_target(1.0) is None
    assert old.next_target(1.0 + checks.blocked_hold_s + 0.1).target_id == 1


def test_a_neighbour_margin_blocks_a_shallow_push_the_fits_would_hide():
    """A tracked neighbour 8 mm into the gripper's path passes the 12 mm allowance; counted 5 mm larger
    (``neighbour_margin_m``: its fit may be that far off) it blocks."""
    r = 0.04
    T, g = grasp_of(np.array([1.0, 0.0, 1.0]), r)
    neighbour = (np.array([[0.92, 0.0, 1.082]]), np.array([0.04]))  # 0.09 - 0.082 = 8 mm in
    for margin, blocked in ((0.0, False), (0.005, True)):
        book = TargetBook(PoseChecks(min_views=1, max_tilt_deg=0.0, neighbour_margin_m=margin), max_queue=4)
        book.offer(1, T, r, 0.0, 0, grasp=g)
        assert book.blocked(book.targets[0], neighbour) is blocked


def test_the_count_is_scored_over_and_under_apart():
    """A fruit counted twice and an apple never counted cancel in the net error: both are reported."""
    from types import SimpleNamespace

    from services.offline.harvest.count import count_errors, count_ids_by_apple
    from services.offline.harvest.log import TreeLog

    apples = {1: (np.array([1.0, 0.0, 1.0]), 0.04), 2: (np.array([1.0, 0.2, 1.0]), 0.04)}
    log = TreeLog()
    truth = SimpleNamespace(apples=[SimpleNamespace(apple_id=1), SimpleNamespace(apple_id=2)])

    def fruit(cid, p):
        return SimpleNamespace(count_id=cid, position_m=np.asarray(p, float))

    # Apple 1 counted by ids 1 and 2 (a drifted track), id 3 on nothing, id 4 merged into id 1.
    frames = [
        [fruit(1, [1.0, 0.0, 1.0]), fruit(3, [1.0, -0.4, 1.0])],
        [fruit(2, [1.01, 0.0, 1.0]), fruit(4, [1.0, 0.0, 1.02])],
    ]
    for fid, fruits in enumerate(frames):
        log.truths[fid] = truth
        log.tracks[fid] = SimpleNamespace(fruits=fruits, merged_count_ids=[4] if fid == 1 else [])
    apple_of, first = count_ids_by_apple(log, apples)
    assert apple_of == {1: 1, 2: 1, 3: None} and first == {1: 0, 3: 0, 2: 1, 4: 1}
    err = count_errors(apple_of, {1, 2})
    assert err["under"] == 1 and err["over_double"] == 1 and err["over_no_apple"] == 1 and err["over"] == 2


def test_a_station_whose_arm_has_nothing_left_need_not_wait_the_idle_time():
    """Every tracked fruit in the box picked, given up or blocked: nothing left; a fruit tracked and
    neither tried nor blocked (it may still become steady) keeps the station waiting."""
    from types import SimpleNamespace

    from services.offline.harvest.log import TreeLog
    from services.offline.harvest.station import arm_has_nothing_left

    lo, hi = np.array([0.2, -0.9, 0.1]), np.array([1.8, 0.9, 2.0])

    def log_with(statuses, blocked=()):
        log = TreeLog()
        fruits = [
            SimpleNamespace(fruit_id=1, position_m=np.array([1.0, 0.0, 1.0])),
            SimpleNamespace(fruit_id=2, position_m=np.array([1.0, 0.2, 1.0])),
            SimpleNamespace(fruit_id=3, position_m=np.array([1.0, 1.5, 1.0])),  # the next station's
        ]
        for fid in range(8):
            log.tracks[fid] = SimpleNamespace(fruits=fruits, blocked_ids=list(blocked))
        for k, (target, state, reason) in enumerate(statuses):
            log.commands.append((0.0, SimpleNamespace(command_id=k, target_id=target)))
            log.statuses.append((0.0, SimpleNamespace(command_id=k, state=state, reason=reason)))
        return log

    picked_1 = [(1, "succeeded", "")]
    assert not arm_has_nothing_left(log_with(picked_1), lo, hi)
    assert arm_has_nothing_left(log_with(picked_1, blocked=[2]), lo, hi)
    assert arm_has_nothing_left(log_with([*picked_1, (2, "failed", "no_fruit")]), lo, hi)
    assert not arm_has_nothing_left(log_with([*picked_1, (2, "failed", "collision")]), lo, hi)
    failed_3x = [*picked_1, *[(2, "failed", "collision")] * 3]
    assert arm_has_nothing_left(log_with(failed_3x), lo, hi)


def test_after_a_collision_the_retry_goes_only_along_a_corridor_the_strict_canopy_check_clears():
    """A shallow patch in the corridor (an apple no detection holds) passes the canopy rule and the
    pick collides. The retry keeps its position (a right estimate never moves 1 cm; before, it waited for
    good: ``not_sent``), but the canopy check turns strict for it: it goes tilted away from the patch."""
    from services.pose_consumer.occupancy import OccupancyMap, corridor_points_in
    from services.runtime.gripper import ArmSpec

    c, r = np.array([1.0, 0.0, 1.0]), 0.04
    T, g = grasp_of(c, r)  # the visible cap; approach +x
    occ = OccupancyMap()
    xs, zs = np.meshgrid(np.arange(0.90, 0.94, 0.005), np.arange(0.99, 1.01, 0.005))
    patch = np.stack([xs.ravel(), np.full(xs.size, 0.037), zs.ravel()], axis=1)  # 13 mm inside, +y side
    for _ in range(2):
        occ.add(patch, [0.0, 0.0, 1.0])
    book = TargetBook(PoseChecks(min_views=1, strict_after_reasons=["collision"]), max_queue=4, occupancy=occ)
    book.offer(1, T, r, 0.0, 0, grasp=g)
    first = book.next_target(0.1)
    pts, spec = occ.near(c, r, 2 * r + 0.09), ArmSpec()
    assert first is not None and np.allclose(first.T_base_grasp[:3, 0], [1.0, 0.0, 0.0])  # straight in
    assert corridor_points_in(first.T_base_grasp, c, r, pts, spec, 0.0075 + 0.012) <= 6  # passes the rule
    assert corridor_points_in(first.T_base_grasp, c, r, pts, spec, 0.012) > 0  # the strict rule would not
    book.send(first)
    book.finish(1, 1.0, picked=False, reason="collision")
    book.offer(1, T, r, 1.1, 0, grasp=g)  # the same estimate again
    again = book.next_target(1.1)
    assert again is not None and again.attempts == 1
    assert np.allclose(again.T_base_grasp[:3, 3], T[:3, 3])  # same position, tilted
    assert corridor_points_in(again.T_base_grasp, c, r, pts, spec, 0.012) == 0
    assert again.T_base_grasp[1, 0] > 0  # its stand-off end swung to -y, away from the patch
