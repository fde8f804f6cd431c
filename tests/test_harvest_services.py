"""The closed loop's service logic on the fake bus: tree camera + truth + removal, judged arm, tracking."""

from __future__ import annotations

import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig
from services.arm_controller.service import ArmControllerService
from services.camera_ingest.config import CameraIngestConfig, SyntheticSourceConfig
from services.camera_ingest.service import CameraIngest
from services.camera_ingest.sources import TreeSource
from services.pose_consumer.config import PoseConsumerConfig
from services.pose_consumer.service import PoseConsumer
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.geometry import default_T_base_camera
from tests.test_services_fakebus import CAMERA, ROBOT, collect, common, grasp_poses, started


def _T(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


EPOCH = m.new_epoch()  # the commander's life: the arm refuses commands without one


def _status(command_id: int, state: str, reason: str = "", epoch: int | None = None) -> bytes:
    epoch = EPOCH if epoch is None else epoch
    return codec.encode(
        m.ArmStatus(
            header=m.make_header(m.ArmStatus.SCHEMA, ROBOT, CAMERA, command_id, time.time_ns(), epoch=epoch),
            command_id=command_id,
            state=state,
            reason=reason,
        )
    )


def _command(command_id: int, T: np.ndarray) -> bytes:
    now = time.time_ns()
    return codec.encode(
        m.ArmCommand(
            header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, command_id, now, epoch=EPOCH),
            command_id=command_id,
            target_id=command_id,
            T_base_grasp=T,
            radius_m=0.04,
            sent_ns=now,
        )
    )


def test_tree_camera_sends_pose_and_truth_and_takes_off_picked_apples():
    hub = FakeHub()
    truths = collect(hub, keys.SIM_TRUTH.any_key())
    frames = collect(hub, keys.FRAME.any_key())
    syn = SyntheticSourceConfig(mode="tree", width=160, height=120, seed=3, n_apples=[5, 7])
    cfg = CameraIngestConfig(common=common("c1"), synthetic=syn, first_worker_wait_s=0.0)
    cam = started(CameraIngest(cfg, FakeBus(hub), source=TreeSource(syn, clock=lambda: 0.0)))
    assert cam.publish_one() and cam.publish_one()
    t0, t1 = (codec.decode(p, m.SimTruth) for _, p in truths)
    f1 = codec.decode(frames[1][1], m.Frame)
    assert t1.header.frame_id == f1.header.frame_id == 1
    assert np.array_equal(f1.T_base_camera, t1.T_base_camera)
    assert not np.array_equal(t0.T_base_camera, t1.T_base_camera)  # the camera shakes
    ids = [a.apple_id for a in t0.apples]
    assert ids == [a.apple_id for a in t1.apples] and len(ids) >= 5
    for a, b in zip(t0.apples, t1.apples):  # the same tree in the base frame
        assert np.allclose(a.centre_m, b.centre_m, atol=1e-9)
    # A failed pick leaves the apple; a succeeded one at another apple's grasp point takes that one off.
    akey, skey = keys.ARM_COMMAND.key(ROBOT, CAMERA), keys.ARM_STATUS.key(ROBOT, CAMERA)
    a, b = t1.apples[0], t1.apples[1]
    hub.deliver(akey, _command(1, _T(a.grasp_position_m)))
    hub.deliver(skey, _status(1, "failed", "detach_failed"))
    hub.deliver(akey, _command(2, _T(b.grasp_position_m)))
    hub.deliver(skey, _status(2, "succeeded"))
    hub.deliver(skey, _status(99, "succeeded"))  # never commanded: counted, nothing removed
    hub.deliver(skey, _status(2, "succeeded", epoch=12345))  # another life's command 2: the same
    cam.drain_inbox()  # the loop handles what the callbacks queued
    assert cam.publish_one()
    left = [x.apple_id for x in codec.decode(truths[-1][1], m.SimTruth).apples]
    assert a.apple_id in left and b.apple_id not in left and len(left) == len(ids) - 1
    assert cam.removed_apples == [b.apple_id]
    bad = cam.metrics.registry.get_sample_value(
        "pomona_bad_messages_total",
        {"service": cam.name, "instance": cam.instance, "reason": "unknown_command"},
    )
    assert bad == 2


def test_a_camera_slower_than_its_rate_still_handles_every_arm_status():
    """A camera that never waits between frames (rendering slower than rate_hz) must still run its
    inbox: a pick's "succeeded" that is never handled leaves the picked apple on the simulated tree."""
    hub = FakeHub()
    truths = collect(hub, keys.SIM_TRUTH.any_key())
    syn = SyntheticSourceConfig(mode="tree", width=160, height=120, seed=3, n_apples=[5, 7])
    cfg = CameraIngestConfig(common=common("c1"), synthetic=syn, first_worker_wait_s=0.0, rate_hz=1000.0)
    cam = started(CameraIngest(cfg, FakeBus(hub), source=TreeSource(syn, clock=lambda: 0.0)))
    cam.step()  # one frame: its truth says where the apples are
    apple = codec.decode(truths[-1][1], m.SimTruth).apples[0]
    akey, skey = keys.ARM_COMMAND.key(ROBOT, CAMERA), keys.ARM_STATUS.key(ROBOT, CAMERA)
    for k in range(10):  # what piles up during a long render: other commands' statuses
        hub.deliver(skey, _status(1000 + k, "executing"))
    hub.deliver(akey, _command(1, _T(apple.grasp_position_m)))
    hub.deliver(skey, _status(1, "succeeded"))
    time.sleep(0.002)  # the 1 ms frame period is over: the next step renders again
    cam.step()
    assert cam.removed_apples == [apple.apple_id]


def test_simulated_arm_judges_picks_against_the_truth():
    hub = FakeHub()
    statuses = collect(hub, keys.ARM_STATUS.any_key())
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0))
    svc = started(ArmControllerService(ArmControllerConfig(common=common("a1")), FakeBus(hub), arm=arm))
    c = np.array([1.0, 0.0, 1.0])
    truth = m.SimTruth(
        header=m.make_header(m.SimTruth.SCHEMA, ROBOT, CAMERA, 0, time.time_ns()),
        scene_seed=1,
        T_base_camera=np.eye(4),
        apples=[
            m.TrueApple(
                apple_id=7,
                centre_m=c,
                radius_m=0.04,
                grasp_position_m=c - [0.03, 0.0, 0.0],
                approach=np.array([1.0, 0.0, 0.0]),
                visible_fraction=0.9,
            )
        ],
    )
    hub.deliver(keys.SIM_TRUTH.key(ROBOT, CAMERA), codec.encode(truth))
    results = []
    offsets = np.array([[-0.03, 0.0, 0.0], [-0.03, -0.02, 0.0], [0.0, 0.5, 0.0]])
    for i, p in enumerate(c + offsets, start=1):
        hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), _command(i, _T(p)))
        svc.step()
        s = codec.decode(statuses[-1][1], m.ArmStatus)
        results.append((s.state, s.reason))
    assert results == [("succeeded", ""), ("failed", "position_off"), ("failed", "no_fruit")]


def test_pose_consumer_tracks_fruit_ids_and_counts_them():
    hub = FakeHub()
    tracks = collect(hub, keys.FRUIT_TRACKS.any_key())
    commands = collect(hub, keys.ARM_COMMAND.any_key())
    pc = started(PoseConsumer(PoseConsumerConfig(common=common("p1"), lost_after_s=0.0), FakeBus(hub)))
    gkey = keys.GRASPS.key(ROBOT, CAMERA)
    a, b = [0.0, 0.0, 0.8], [0.2, 0.0, 1.0]
    rng = np.random.default_rng(0)
    for fid in range(5):
        pts = [np.add(a, rng.normal(0, 0.005, 3)), np.add(b, rng.normal(0, 0.005, 3))]
        order = [1, 0] if fid % 2 else [0, 1]
        hub.deliver(gkey, codec.encode(grasp_poses(fid, [pts[i] for i in order])))
        pc.drain_inbox()  # one frame at a time: the pose consumer keeps only the newest waiting
    got = [codec.decode(p, m.FruitTracks) for _, p in tracks]
    assert [t.header.frame_id for t in got] == list(range(5))
    by_index = [{f.detection_index: f.fruit_id for f in t.fruits} for t in got]
    assert by_index[0] == {0: 0, 1: 0}  # seen once: tentative, not a fruit yet
    id_b, id_a = by_index[1][0], by_index[1][1]  # frame 1 lists b first
    assert id_a != id_b and 0 not in (id_a, id_b)
    for fid, ids in enumerate(by_index[1:], start=1):
        assert (ids[0], ids[1]) == ((id_b, id_a) if fid % 2 else (id_a, id_b))
    assert got[-1].n_counted == 2
    assert pc.metrics.registry.get_sample_value("pomona_fruits_counted_total") == 2
    pc.step()
    cmd = codec.decode(commands[0][1], m.ArmCommand)
    assert cmd.target_id == id_a  # the nearer fruit, sent with its fruit id


def test_tree_source_on_a_moving_platform_visits_each_station_tree():
    now = {"t": 0.0}
    syn = SyntheticSourceConfig(
        mode="tree",
        width=160,
        height=120,
        seed=3,
        platform_speed_m_s=0.5,
        station_spacing_m=2.0,
        station_dwell_s=10.0,
        n_stations=2,
    )
    src = TreeSource(syn, clock=lambda: now["t"])
    at0 = src.read()
    now["t"] = 12.0  # 1 m along the row, moving
    moving = src.read()
    now["t"] = 20.0  # parked at station 1
    at1 = src.read()
    assert (at0.truth.station, moving.truth.station, at1.truth.station) == (0, -1, 1)
    y = [f.T_base_camera[1, 3] for f in (at0, moving, at1)]
    assert abs(y[0]) < 0.02 and abs(y[1] - 1.0) < 0.02 and abs(y[2] - 2.0) < 0.02
    assert all(a.apple_id < 1000 for a in at0.truth.apples)
    assert all(1000 <= a.apple_id < 2000 for a in at1.truth.apples) and at1.truth.scene_seed == 4
    # Tree 1 stands 2 m along the row: its apples are seen from station 1 as tree 0's from station 0.
    c0 = np.mean([a.centre_m for a in at0.truth.apples], axis=0)
    c1 = np.mean([a.centre_m for a in at1.truth.apples], axis=0)
    assert c1[1] - c0[1] > 1.0


def test_tree_source_renders_an_orchard_tree_under_a_condition():
    import pytest

    from services.camera_ingest.sources import SourceError

    syn = SyntheticSourceConfig(
        mode="tree", width=160, height=120, seed=3, scene="orchard", condition="combined", n_apples=[40, 60]
    )
    src = TreeSource(syn, clock=lambda: 0.0)
    f = src.read()
    assert 30 <= len(f.truth.apples) <= 60
    assert src.scene.depth.outlier_fraction[1] > 0 and src.scene.dense_clutter
    with pytest.raises(SourceError, match="condition"):
        TreeSource(SyntheticSourceConfig(mode="tree", scene="orchard", condition="fog"))
    with pytest.raises(SourceError, match="scene"):
        TreeSource(SyntheticSourceConfig(mode="tree", scene="forest"))


def test_pose_consumer_sends_no_command_through_a_blocked_corridor():
    """A fruit whose path the camera sees occupied (obstacle points that came with the grasps, a fruit no
    detection holds) is never sent: counted ``blocked``, named in FruitTracks; without them it is sent."""
    from tests.test_services_fakebus import camera_says, one_view_config

    fruit = [0.0, 0.0, 0.6]  # camera frame; grasp_poses' approach is the camera's +z
    zs, xs = np.meshgrid(np.linspace(0.50, 0.53, 4), np.linspace(-0.02, 0.02, 5))
    hidden = np.stack([xs.ravel(), np.zeros(xs.size), zs.ravel()], axis=1).astype(np.float32)

    def run(obstacles: np.ndarray) -> tuple[list, PoseConsumer, list]:
        hub = FakeHub()
        commands = collect(hub, keys.ARM_COMMAND.any_key())
        tracks = collect(hub, keys.FRUIT_TRACKS.any_key())
        pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
        camera_says(hub, 3)
        for fid in range(3):  # the map needs a voxel in 2 frames
            msg = grasp_poses(fid, [fruit])
            msg.obstacle_points_m = obstacles
            msg.T_base_camera = default_T_base_camera()
            hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(msg))
            pc.step()
        return commands, pc, tracks

    commands, pc, tracks = run(hidden)
    assert commands == []
    blocked = pc.metrics.registry.get_sample_value("pomona_poses_rejected_total", {"reason": "blocked"})
    assert blocked == 1
    last = codec.decode(tracks[-1][1], m.FruitTracks)
    assert last.blocked_ids == [last.fruits[0].fruit_id]
    commands, pc, _ = run(np.zeros((0, 3), np.float32))
    assert len(commands) == 1


def test_a_neighbour_the_tracker_gives_no_id_still_bounds_the_approach():
    """A smaller apple touching a larger one, a little in front of it: its fit falls in the larger
    one's gate and the tracker gives it no fruit id. Its sphere still counts in the clearance check: the
    command that goes out clears it (tilted), where before the straight approach pushed it 15 mm."""
    from services.pose_consumer.config import PoseChecks
    from services.runtime.gripper import ArmSpec, gripper_intrusion_m
    from tests.test_services_fakebus import camera_says, one_view_config

    target, r_t = np.array([0.0, 0.0, 0.6]), 0.044  # camera frame; the approach is the camera's +z
    neighbour, r_n = np.array([0.07, 0.0, 0.57]), 0.0315

    def frame(fid: int, with_neighbour: bool) -> m.GraspPoses:
        msg = grasp_poses(fid, [target, neighbour] if with_neighbour else [target], radius=r_t)
        if with_neighbour:
            msg.grasps[1].radius_m = r_n
        return msg

    def run(untracked_fit_frames: int) -> tuple[list, list]:
        hub = FakeHub()
        commands = collect(hub, keys.ARM_COMMAND.any_key())
        tracks = collect(hub, keys.FRUIT_TRACKS.any_key())
        cfg = one_view_config()
        cfg.checks = PoseChecks(min_views=3, pose_window=3, untracked_fit_frames=untracked_fit_frames)
        cfg.occupancy.enabled = False  # fruit spheres only
        pc = started(PoseConsumer(cfg, FakeBus(hub)))
        camera_says(hub, 4)
        for fid in range(4):  # the larger apple alone first (the smaller one hidden), then both
            hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(frame(fid, fid >= 1)))
            pc.step()
        return commands, tracks

    T_bc = default_T_base_camera()
    c_t, c_n = (T_bc[:3, :3] @ c + T_bc[:3, 3] for c in (target, neighbour))

    def push_m(cmd: m.ArmCommand) -> float:
        return float(
            gripper_intrusion_m(cmd.T_base_grasp, c_t, r_t, c_n[None], np.array([r_n]), ArmSpec())[0]
        )

    commands, tracks = run(0)  # the rule before: tracked fruit only
    last = codec.decode(tracks[-1][1], m.FruitTracks)
    assert [f.fruit_id for f in last.fruits if f.fruit_id] == [last.fruits[0].fruit_id]  # no id for it
    assert push_m(codec.decode(commands[0][1], m.ArmCommand)) > 0.015  # the arm's collision
    commands, _ = run(PoseChecks().untracked_fit_frames)
    assert commands and push_m(codec.decode(commands[0][1], m.ArmCommand)) <= PoseChecks().max_push_m


def test_a_disarmed_arm_is_not_handed_every_fruit_in_turn():
    """The arm refuses ``disarmed``: the fruit is not given up and the next is not sent at once. No command
    goes out for ``refused_backoff_s``; then the same fruit is sent again, still its first attempt."""
    from tests.test_services_fakebus import camera_says, one_view_config

    hub = FakeHub()
    commands = collect(hub, keys.ARM_COMMAND.any_key())
    cfg = one_view_config()
    cfg.checks.refused_backoff_s = 0.3
    pc = started(PoseConsumer(cfg, FakeBus(hub)))
    camera_says(hub, 1)
    hub.deliver(
        keys.GRASPS.key(ROBOT, CAMERA), codec.encode(grasp_poses(0, [[0.0, 0.0, 0.6], [0.15, 0.0, 0.7]]))
    )
    pc.step()
    first = codec.decode(commands[0][1], m.ArmCommand)
    hub.deliver(
        keys.ARM_STATUS.key(ROBOT, CAMERA), _status(first.command_id, "rejected", "disarmed", pc.epoch)
    )
    pc.step()
    t_refused = time.monotonic()
    while time.monotonic() - t_refused < 0.2:
        pc.step()
    assert len(commands) == 1, "a command sent during the back-off after a refusal"
    while len(commands) == 1 and time.monotonic() - t_refused < 3.0:
        pc.step()
        time.sleep(0.02)
    again = codec.decode(commands[1][1], m.ArmCommand)
    assert again.target_id == first.target_id and again.command_id == first.command_id + 1
    assert pc.book.targets[0].attempts == 1
