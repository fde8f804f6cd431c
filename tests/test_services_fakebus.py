"""Service logic on the fake bus: latest-value drops, bad input, dispatch, each stage's output."""

from __future__ import annotations

import time
import zlib

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import SimulatedArm, URArm
from services.arm_controller.config import ArmControllerConfig, SimArmConfig, URArmConfig
from services.arm_controller.service import ArmControllerService
from services.cloud_processing.config import CloudProcessingConfig
from services.cloud_processing.service import CloudProcessing
from services.grasp_estimation.config import GraspEstimationConfig
from services.grasp_estimation.service import GraspEstimation
from services.pose_consumer.config import PoseChecks, PoseConsumerConfig, TrackingConfig
from services.pose_consumer.service import PoseConsumer
from services.recognition.config import RecognitionConfig
from services.recognition.postprocess import BoxMask, RecognitionResult
from services.recognition.service import Recognition, detections_message
from services.runtime.bus import FakeBus, FakeHub, key_matches
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.geometry import default_T_base_camera
from services.runtime.gripper import ArmSpec
from services.runtime.service import Dispatcher, camera_offset
from tests.clouds import sphere_cap

ROBOT, CAMERA = "harvester1", "cam0"


def common(instance: str) -> CommonConfig:
    return CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance=instance))


def counter(svc, name: str, **labels) -> float:
    value = svc.metrics.registry.get_sample_value(
        name, {"service": svc.name, "instance": svc.instance, **labels}
    )
    return value or 0.0


def frame_msg(frame_id: int, h: int = 48, w: int = 64, depth_mm: int = 800) -> m.Frame:
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, ROBOT, CAMERA, frame_id, time.time_ns()),
        color=np.full((h, w, 3), 128, np.uint8),
        depth=np.full((h, w), depth_mm, np.uint16),
        intrinsics=m.CameraIntrinsics(fx=60.0, fy=60.0, cx=w / 2, cy=h / 2, width=w, height=h),
    )


class FakeDasnet:
    """Finds one 'apple' in the image centre (a fake for the stage logic, not a model)."""

    def __init__(self, n: int = 1) -> None:
        self.n = n
        self.path = type("P", (), {"name": "fake.onnx"})()
        self.calls = 0

    def detect(self, color):
        self.calls += 1
        h, w = color.shape[:2]
        masks = np.zeros((self.n, h, w), bool)
        masks[:, h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = True
        return RecognitionResult(
            boxes_xyxy=np.tile(np.array([w / 4, h / 4, 3 * w / 4, 3 * h / 4], np.float32), (self.n, 1)),
            scores=np.full(self.n, 0.9, np.float32),
            class_ids=np.zeros(self.n, np.int32),
            masks=[BoxMask.from_full(mk) for mk in masks],
        )


def started(svc):
    svc.start()
    return svc


def collect(hub: FakeHub, key_expr: str) -> list[tuple[str, bytes]]:
    got: list[tuple[str, bytes]] = []
    hub.subscribers.append((key_expr, lambda k, p: got.append((k, p))))
    return got


def test_key_matching_follows_zenoh_rules():
    assert key_matches("a/*/c", "a/b/c") and not key_matches("a/*/c", "a/b/x/c")
    assert key_matches("a/**", "a") and key_matches("a/**", "a/b/c")
    assert key_matches("pomona/r/c/frame/v1/**", "pomona/r/c/frame/v1/to/w1")
    # Zenoh's "$*" (a part of a chunk): the hand-written matcher said no here, Zenoh says yes.
    assert key_matches("pomona/*/cam$*/**", "pomona/harvester1/cam1/frame/v1")
    assert key_matches("pomona/*/cam$*/**", "pomona/harvester1/cam/frame/v1")
    assert not key_matches("pomona/*/cam$*/**", "pomona/harvester1/left/frame/v1")
    # Not a key expression Zenoh takes: matches nothing (it could never be published or subscribed).
    assert not key_matches("a//b", "a//b") and not key_matches("a/**", "a//b")


def test_key_matching_many_double_stars_is_not_exponential():
    """Eight ``**`` against a 23-chunk key took the backtracking matcher 6.7 s; Zenoh's is linear."""
    import time

    miss = "/".join(["**", "x"] * 8), "/".join(["y"] * 23)
    hit = "/".join(["a"] + ["**", "b"] * 8), "/".join(["a"] + ["b"] * 22)
    t0 = time.perf_counter()
    for _ in range(10):
        assert not key_matches(*miss)
        assert key_matches(*hit)
    assert time.perf_counter() - t0 < 2.0  # 20 calls; the old matcher took seconds for one


def test_fake_bus_delivers_by_zenoh_rules():
    hub = FakeHub()
    got = collect(hub, "pomona/*/cam$*/**")
    FakeBus(hub).put(keys.FRAME, keys.FRAME.key(ROBOT, "cam7"), b"x")
    FakeBus(hub).put(keys.FRAME, keys.FRAME.key(ROBOT, "left"), b"y")
    assert [p for _, p in got] == [b"x"]


def test_recognition_latest_value_bad_input_and_no_fruit():
    hub = FakeHub()
    drops = collect(hub, keys.DROPPED.any_key())
    cloud_worker = FakeBus(hub)
    cloud_worker.declare_token(keys.liveliness_key(ROBOT, "cloud_processing", "c1"))
    out = collect(hub, keys.DETECTIONS.worker_key(ROBOT, CAMERA, "c1"))
    rec = started(Recognition(RecognitionConfig(common=common("r1")), FakeBus(hub), model=FakeDasnet()))
    in_key = keys.FRAME.worker_key(ROBOT, CAMERA, "r1")
    # Two frames arrive while the stage is busy: the older is replaced (stale), the newer processed.
    hub.deliver(in_key, codec.encode(frame_msg(1)))
    hub.deliver(in_key, codec.encode(frame_msg(2)))
    rec.step()
    assert [codec.decode(p, m.Detections).header.frame_id for _, p in out] == [2]
    assert [codec.decode(p, m.FrameDropped).reason for _, p in drops] == ["stale"]
    # Garbage and a frame whose arrays do not match their shapes: counted by reason, the stage goes on.
    hub.deliver(in_key, b"\x00garbage")
    bad = codec._encode_value(frame_msg(3))
    bad["depth"]["shape"] = [10, 10]
    import msgpack

    hub.deliver(in_key, msgpack.packb(bad))
    assert counter(rec, "pomona_bad_messages_total", reason="not_msgpack") == 1
    assert counter(rec, "pomona_bad_messages_total", reason="bad_shape") == 1
    assert counter(rec, "pomona_frames_dropped_total", reason="bad_input") == 2
    rec.model.n = 0
    hub.deliver(in_key, codec.encode(frame_msg(4)))
    rec.step()
    assert codec.decode(drops[-1][1], m.FrameDropped).reason == "no_fruit"
    det = codec.decode(out[0][1], m.Detections)
    assert det.instances[0].mask.to_full(48, 64).sum() == 24 * 32
    # The depth under the box and the frame's camera facts ride along.
    crop = det.instances[0].depth
    assert (crop.x0, crop.y0, crop.depth.shape) == (16, 12, (24, 32))
    assert np.array_equal(crop.depth, frame_msg(2).depth[12:36, 16:48])
    assert (det.intrinsics.fx, det.intrinsics.width, det.depth_scale_m) == (60.0, 64, 0.001)
    rec.close()


def test_dispatcher_splits_frames_and_fails_over():
    hub = FakeHub()
    a, b = FakeBus(hub), FakeBus(hub)
    ta = a.declare_token(keys.liveliness_key(ROBOT, "recognition", "w-a"))
    b.declare_token(keys.liveliness_key(ROBOT, "recognition", "w-b"))
    d = Dispatcher(FakeBus(hub), ROBOT, "recognition")
    chosen = [d.choose(i) for i in range(6)]
    assert chosen == ["w-a", "w-b"] * 3  # each frame to exactly one worker, alternating
    ta.close()  # worker a dies: its liveliness token goes
    assert {d.choose(i) for i in range(6)} == {"w-b"}


def test_dispatcher_spreads_cameras_over_the_workers():
    # Issue 34: two cameras at one rate both start at frame 0; frame k of each must not go to the same
    # worker at the same moment while the other idles.
    hub = FakeHub()
    tokens = {w: FakeBus(hub).declare_token(keys.liveliness_key(ROBOT, "recognition", w)) for w in "ab"}
    d = Dispatcher(FakeBus(hub), ROBOT, "recognition")
    for k in range(6):
        assert d.choose(k, "cam0") != d.choose(k, "cam1"), k
        assert {d.choose(k, c) for c in ("cam0", "cam1")} == {"a", "b"}
    # Any name: a stable offset (the same in every process), each camera still alternating.
    assert camera_offset("front") == camera_offset("front") == zlib.crc32(b"front")
    assert [d.choose(k, "front") for k in range(4)] == [d.choose(k, "front") for k in range(4)]
    assert len({d.choose(k, "front") for k in range(2)}) == 2
    tokens["a"].close()  # churn: what is left takes every camera's frames
    assert {d.choose(k, c) for k in range(4) for c in ("cam0", "cam1")} == {"b"}


def test_no_live_worker_is_a_counted_drop():
    hub = FakeHub()
    drops = collect(hub, keys.DROPPED.any_key())
    rec = started(Recognition(RecognitionConfig(common=common("r1")), FakeBus(hub), model=FakeDasnet()))
    hub.deliver(keys.FRAME.worker_key(ROBOT, CAMERA, "r1"), codec.encode(frame_msg(5)))
    rec.step()
    assert [codec.decode(p, m.FrameDropped).reason for _, p in drops] == ["no_worker"]


def detections_for(frame: m.Frame, masks: list[np.ndarray]) -> m.Detections:
    """What recognition sends for these masks (boxes = the masks' extents), through its own conversion."""
    boxes = []
    for mk in masks:
        ys, xs = np.nonzero(mk)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] if ys.size else [0, 0, 0, 0])
    result = RecognitionResult(
        boxes_xyxy=np.array(boxes, np.float32).reshape(-1, 4),
        scores=np.full(len(masks), 0.9, np.float32),
        class_ids=np.zeros(len(masks), np.int32),
        masks=[BoxMask.from_full(mk) for mk in masks],
    )
    header = m.make_header(m.Detections.SCHEMA, ROBOT, CAMERA, frame.header.frame_id, frame.header.stamp_ns)
    return detections_message(frame, result, header, "fake.onnx")


def test_cloud_processing_uses_the_depth_on_the_detections_and_rejects_by_reason():
    from services.orchard_sim import CameraConfig, SceneConfig, render_frame

    cam = CameraConfig()
    synth = render_frame(SceneConfig(camera=cam, n_apples=(3, 3)), seed=11)
    mounting = default_T_base_camera()
    frame = m.Frame(
        header=m.make_header(m.Frame.SCHEMA, ROBOT, CAMERA, 7, time.time_ns()),
        color=synth.color,
        depth=synth.depth_mm,
        intrinsics=m.CameraIntrinsics(
            fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height
        ),
        T_base_camera=mounting,
    )
    hub = FakeHub()
    FakeBus(hub).declare_token(keys.liveliness_key(ROBOT, "grasp_estimation", "g1"))
    out = collect(hub, keys.CLOUDS.worker_key(ROBOT, CAMERA, "g1"))
    drops = collect(hub, keys.DROPPED.any_key())
    svc = started(CloudProcessing(CloudProcessingConfig(common=common("c1")), FakeBus(hub)))
    # The frame itself is on the bus too, but cloud processing does not listen to it.
    hub.deliver(keys.FRAME.worker_key(ROBOT, CAMERA, "r1"), codec.encode(frame))
    assert counter(svc, "pomona_messages_in_total") == 0
    masks = [synth.instance_ids == i + 1 for i in range(len(synth.apples))]
    tiny = np.zeros_like(masks[0])
    tiny[0, 0] = True
    empty = np.zeros_like(masks[0])
    det = detections_for(frame, [*masks, tiny, empty])
    payload = codec.encode(det)
    hub.deliver(keys.DETECTIONS.worker_key(ROBOT, CAMERA, "c1"), payload)
    svc.step()
    assert counter(svc, "pomona_bus_received_bytes_total", topic="detections") == len(payload)
    assert len(out) == 1, f"no clouds; drops: {[codec.decode(p, m.FrameDropped).reason for _, p in drops]}"
    msg = codec.decode(out[0][1], m.FruitClouds)
    assert msg.n_detections == len(masks) + 2
    assert np.array_equal(msg.T_base_camera, mounting)
    reasons = {r.detection_index: r.reason for r in msg.rejected}
    assert reasons[len(masks) + 1] == "empty_mask"
    assert reasons[len(masks)] in ("too_few_points", "no_depth")
    for c in msg.clouds:
        truth = synth.apples[c.detection_index]
        assert c.points.shape == (200, 3)
        # The visible-surface centroid lies within one radius of the true centre.
        assert np.linalg.norm(c.centre_m - truth.centre_m) < truth.radius_m * 1.2
    # Detections of the shape before the depth crops (no intrinsics, no crops): dropped as no_depth.
    old = m.Detections(
        header=m.make_header(m.Detections.SCHEMA, ROBOT, CAMERA, 8, time.time_ns()),
        image_width=cam.width,
        image_height=cam.height,
        instances=[
            m.Instance(box_xyxy=np.zeros(4, np.float32), score=0.9, mask=m.PackedMask.from_full(masks[0]))
        ],
    )
    hub.deliver(keys.DETECTIONS.worker_key(ROBOT, CAMERA, "c1"), codec.encode(old))
    svc.step()
    assert codec.decode(drops[-1][1], m.FrameDropped).reason == "no_depth"


def test_grasp_estimation_ransac_publishes_base_frame_poses():
    hub = FakeHub()
    out = collect(hub, keys.GRASPS.any_key())
    svc = started(GraspEstimation(GraspEstimationConfig(common=common("g1"), method="ransac"), FakeBus(hub)))
    pts = sphere_cap([0.05, 0.0, 0.9], 0.04, 200, np.random.default_rng(0))
    clouds = m.FruitClouds(
        header=m.make_header(m.FruitClouds.SCHEMA, ROBOT, CAMERA, 3, time.time_ns()),
        clouds=[
            m.FruitCloud(detection_index=0, points=pts, centre_m=pts.mean(0)),
            m.FruitCloud(detection_index=1, points=pts[:50], centre_m=pts.mean(0)),
        ],
        n_detections=2,
        T_base_camera=default_T_base_camera(),
    )
    hub.deliver(keys.CLOUDS.worker_key(ROBOT, CAMERA, "g1"), codec.encode(clouds))
    svc.step()
    msg = codec.decode(out[0][1], m.GraspPoses)
    assert len(msg.grasps) == 1 and msg.grasps[0].method == "ransac"
    g = msg.grasps[0]
    assert abs(g.radius_m - 0.04) < 0.003 and np.linalg.norm(g.centre_m - [0.05, 0.0, 0.9]) < 0.005
    assert np.allclose(g.T_base_grasp, default_T_base_camera() @ g.T_camera_grasp)
    assert counter(svc, "pomona_fruits_rejected_total", reason="bad_point_count") == 1
    # Without a mounting on the clouds there is no base-frame pose (the pose consumer rejects it).
    clouds.T_base_camera = None
    clouds.header.frame_id = 4
    hub.deliver(keys.CLOUDS.worker_key(ROBOT, CAMERA, "g1"), codec.encode(clouds))
    svc.step()
    assert codec.decode(out[1][1], m.GraspPoses).grasps[0].T_base_grasp is None


def grasp_poses(frame_id: int, positions, radius=0.04, theta=0.0, stamp_ns=None) -> m.GraspPoses:
    from services.runtime.geometry import T_camera_grasp

    grasps = []
    for i, p in enumerate(positions):
        T = T_camera_grasp(np.asarray(p), theta, 0.0)
        grasps.append(
            m.Grasp(
                detection_index=i,
                centre_m=np.asarray(p, np.float32),
                radius_m=radius,
                position_m=np.asarray(p, np.float32),
                theta_rad=theta,
                phi_rad=0.0,
                T_camera_grasp=T,
                T_base_grasp=default_T_base_camera() @ T,
            )
        )
    return m.GraspPoses(
        header=m.make_header(m.GraspPoses.SCHEMA, ROBOT, CAMERA, frame_id, stamp_ns or time.time_ns()),
        grasps=grasps,
    )


def one_view_config() -> PoseConsumerConfig:
    """A fruit counts from its first sighting and is picked from its latest view alone (the defaults
    confirm it in 2 frames and pick from the median of 3 or more: tests/test_tracker.py,
    tests/test_harvest_core.py)."""
    return PoseConsumerConfig(
        common=common("p1"),
        lost_after_s=0.0,
        checks=PoseChecks(min_views=1, pose_window=1),
        tracking=TrackingConfig(confirm_hits=1),
    )


def camera_says(hub: FakeHub, next_frame_id: int, epoch: int = 0, camera: str = CAMERA) -> None:
    """The camera's own count (``CameraStatus``): the pose consumer's ledger counts a life it confirmed."""
    h = m.make_header(m.CameraStatus.SCHEMA, ROBOT, camera, next_frame_id, time.time_ns(), epoch=epoch)
    status = m.CameraStatus(header=h, frames_sent=next_frame_id)
    hub.deliver(keys.CAMERA_STATUS.key(ROBOT, camera), codec.encode(status))


def test_pose_consumer_checks_dedups_orders_and_accounts():
    hub = FakeHub()
    commands = collect(hub, keys.ARM_COMMAND.any_key())
    pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
    camera_says(hub, 1)
    reg = pc.metrics.registry
    gkey = keys.GRASPS.key(ROBOT, CAMERA)
    near, far = [0.0, 0.0, 0.6], [0.1, 0.0, 1.2]
    # One frame at a time: the pose consumer keeps only the newest poses waiting (the rest are stale).
    hub.deliver(gkey, codec.encode(grasp_poses(0, [far, near])))
    pc.drain_inbox()
    hub.deliver(gkey, codec.encode(grasp_poses(1, [[0.0, 0.0, 0.61]])))  # the same fruit again
    pc.drain_inbox()
    hub.deliver(gkey, codec.encode(grasp_poses(2, [[0.0, 0.0, 5.0]])))  # outside the workspace
    pc.drain_inbox()
    hub.deliver(gkey, codec.encode(grasp_poses(3, [[0.2, 0.1, 0.8]], radius=0.005)))  # defective depth
    pc.drain_inbox()
    hub.deliver(gkey, codec.encode(grasp_poses(4, [[0.2, 0.1, 0.8]], theta=1.2)))
    pc.drain_inbox()
    hub.deliver(
        gkey, codec.encode(grasp_poses(5, [[0.2, 0.1, 0.8]], stamp_ns=time.time_ns() - 5_000_000_000))
    )
    pc.drain_inbox()
    hub.deliver(gkey, b"garbage")
    hub.deliver(
        keys.DROPPED.key(ROBOT, CAMERA),
        codec.encode(
            m.FrameDropped(
                header=m.make_header(m.FrameDropped.SCHEMA, ROBOT, CAMERA, 6, time.time_ns()),
                stage="recognition",
                reason="no_fruit",
            )
        ),
    )
    unmounted = grasp_poses(8, [[0.2, 0.1, 0.8]])  # frame 7 never arrives: lost
    unmounted.grasps[0].T_base_grasp = None  # no camera mounting known: no base-frame pose
    hub.deliver(gkey, codec.encode(unmounted))
    pc.step()
    rej = {
        r: reg.get_sample_value("pomona_poses_rejected_total", {"reason": r})
        for r in ("outside_workspace", "radius_out_of_range", "angle_out_of_range", "stale")
    }
    assert rej == {"outside_workspace": 1, "radius_out_of_range": 1, "angle_out_of_range": 1, "stale": 1}
    assert reg.get_sample_value("pomona_poses_rejected_total", {"reason": "no_mounting"}) == 1
    assert len(commands) == 1
    first = codec.decode(commands[0][1], m.ArmCommand)
    assert np.allclose(first.T_base_grasp[:3, 3], (default_T_base_camera() @ np.r_[0.0, 0.0, 0.61, 1.0])[:3])
    # The arm reports success: the nearest fruit is done; the far one goes next; the near one never again.
    hub.deliver(
        keys.ARM_STATUS.key(ROBOT, CAMERA),
        codec.encode(
            m.ArmStatus(
                header=m.make_header(
                    m.ArmStatus.SCHEMA, ROBOT, CAMERA, 1, time.time_ns(), epoch=first.header.epoch
                ),
                command_id=first.command_id,
                state="succeeded",
            )
        ),
    )
    hub.deliver(gkey, codec.encode(grasp_poses(9, [near, far])))
    pc.step()
    second = codec.decode(commands[1][1], m.ArmCommand)
    assert second.T_base_grasp[0, 3] > 1.1  # the far fruit
    assert reg.get_sample_value("pomona_poses_rejected_total", {"reason": "duplicate"}) == 1
    acc = {
        o: reg.get_sample_value("pomona_frames_accounted_total", {"outcome": o, "stage": s, "reason": r})
        for o, s, r in [
            ("processed", "", ""),
            ("dropped", "recognition", "no_fruit"),
            ("lost", "", "timeout"),
        ]
    }
    assert acc == {"processed": 8, "dropped": 1, "lost": 1}
    assert reg.get_sample_value("pomona_e2e_latency_seconds_count") == 8
    assert reg.get_sample_value("pomona_live_instances", {"stage": "pose_consumer"}) == 1
    assert (
        pc.metrics.registry.get_sample_value(
            "pomona_bad_messages_total",
            {"service": pc.name, "instance": pc.instance, "reason": "not_msgpack"},
        )
        == 1
    )


def test_arm_controller_runs_one_pick_at_a_time():
    hub = FakeHub()
    statuses = collect(hub, keys.ARM_STATUS.any_key())
    arm = SimulatedArm(SimArmConfig(time_scale=0.0, success_rate=1.0))
    svc = started(ArmControllerService(ArmControllerConfig(common=common("a1")), FakeBus(hub), arm=arm))

    epoch = m.new_epoch()
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 1.0]  # inside the arm's workspace

    def cmd(i):
        now = time.time_ns()
        return codec.encode(
            m.ArmCommand(
                header=m.make_header(m.ArmCommand.SCHEMA, ROBOT, CAMERA, i, now, epoch=epoch),
                command_id=i,
                target_id=i,
                T_base_grasp=T,
                radius_m=0.04,
                sent_ns=now,
            )
        )

    hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), cmd(1))
    hub.deliver(keys.ARM_COMMAND.key(ROBOT, CAMERA), cmd(2))  # arm busy: rejected
    svc.step()
    states = [(s.command_id, s.state) for s in (codec.decode(p, m.ArmStatus) for _, p in statuses)]
    assert states == [(1, "accepted"), (2, "rejected"), (1, "executing"), (1, "succeeded")]
    assert len(arm.picks) == 1


def test_simulated_arm_timing_is_realistic():
    T = np.eye(4)
    T[:3, 3] = [1.42, 0.0, 1.0]  # approach along +x: the stand-off point is 1 m from home
    fast = ArmSpec(speed_m_s=1.0, accel_m_s2=1.5, approach_speed_m_s=0.25)  # a UR5 at full tool speed
    r = SimulatedArm(SimArmConfig(time_scale=0.0), fast).pick(T, 0.04)
    # 1 m at 1 m/s (1.5 m/s2) out and back, 12 cm in and out at 0.25 m/s, grasp, detach, drop
    free, straight = 1.0 / 1.0 + 1.0 / 1.5, 0.12 / 0.25 + 0.25 / 1.5
    assert r.duration_s == pytest.approx(2 * free + 2 * straight + 0.4 + 0.6 + 0.3)
    assert 4.0 < r.duration_s < 6.5  # Silwal et al. 2017: about 6 s a fruit
    # The shipped robot (the UR config's 0.25 m/s, 0.5 m/s2, approach 0.1 m/s): the same cycle, slower.
    shipped = SimulatedArm(SimArmConfig(time_scale=0.0))
    free, straight = 1.0 / 0.25 + 0.25 / 0.5, 0.12 / 0.1 + 0.1 / 0.5
    assert shipped.pick(T, 0.04).duration_s == pytest.approx(2 * free + 2 * straight + 0.4 + 0.6 + 0.3)
    # A command may ask for a slower approach: honoured.
    slow = shipped.pick(T, 0.04, approach_speed_m_s=0.05).duration_s
    assert slow == pytest.approx(2 * free + 2 * (0.12 / 0.05 + 0.05 / 0.5) + 1.3)


class FakeRTDE:
    def __init__(self, fail_at: int | None = None):
        self.moves: list[list[float]] = []
        self.outputs: list[tuple[int, bool]] = []
        self.fail_at = fail_at

    def moveL(self, pose, speed, accel, asynchronous=False):
        self.moves.append(pose)
        return self.fail_at is None or len(self.moves) != self.fail_at

    def getAsyncOperationProgress(self):
        return -1  # every move has finished at once

    def setWatchdog(self, min_frequency):
        self.watchdog_hz = min_frequency
        return True

    def kickWatchdog(self):
        return True

    def stopL(self, decel):
        pass

    def setStandardDigitalOut(self, n, value):
        self.outputs.append((n, value))

    def isProtectiveStopped(self):
        return False

    def stopScript(self):
        pass

    def disconnect(self):
        pass


def test_ur_arm_sequence_with_fake_rtde():
    fake = FakeRTDE()
    arm = URArm(URArmConfig(), control=fake, receive=fake, io=fake, sleep=lambda _s: None)
    T = default_T_base_camera() @ __import__("services.runtime.geometry", fromlist=["x"]).T_camera_grasp(
        np.array([0.0, 0.0, 0.8]), 0.0, 0.0
    )
    assert arm.pick(T, 0.04).success
    pre, at = np.array(fake.moves[0][:3]), np.array(fake.moves[1][:3])
    # approach along gripper x, from the robot's stand-off (ArmSpec.standoff_m) beyond the fruit's surface
    assert np.allclose(at, T[:3, 3]) and np.allclose(at - pre, T[:3, 0] * (0.04 + ArmSpec().standoff_m))
    assert fake.outputs == [(0, True), (0, False)]
    failing = FakeRTDE(fail_at=1)
    r = URArm(URArmConfig(), control=failing, receive=failing, io=failing).pick(T, 0.04)
    assert not r.success and r.reason == "unreachable"


def test_detections_carry_the_depth_under_box_and_mask():
    frame = frame_msg(1)
    frame.depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    mask = np.zeros((48, 64), bool)
    mask[10:20, 28:40] = True  # reaches two pixels left of the box
    result = RecognitionResult(
        boxes_xyxy=np.array([[30.0, 10.0, 40.0, 20.0]], np.float32),
        scores=np.array([1.2], np.float32),  # clamped to 1 on the wire
        class_ids=np.zeros(1, np.int32),
        masks=[BoxMask.from_full(mask)],
    )
    det = detections_message(frame, result, frame.header, "m.onnx")
    crop = det.instances[0].depth
    assert (crop.x0, crop.y0, crop.depth.shape) == (28, 10, (10, 12))
    assert np.array_equal(crop.depth, frame.depth[10:20, 28:40])
    assert det.instances[0].score == 1.0 and det.model == "m.onnx"


def test_an_earlier_life_s_status_never_closes_a_new_command():
    """Command ids restart at 1 in every pose-consumer life: a "succeeded" for command 1 from an earlier
    life (its epoch) must not mark this life's command 1 picked (issue 23)."""
    hub = FakeHub()
    commands = collect(hub, keys.ARM_COMMAND.any_key())
    pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
    hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(grasp_poses(0, [[0.0, 0.0, 0.6]])))
    pc.step()
    first = codec.decode(commands[0][1], m.ArmCommand)
    assert first.command_id == 1 and first.header.epoch == pc.epoch > 0

    def status(epoch: int) -> bytes:
        return codec.encode(
            m.ArmStatus(
                header=m.make_header(m.ArmStatus.SCHEMA, ROBOT, CAMERA, 1, time.time_ns(), epoch=epoch),
                command_id=1,
                state="succeeded",
            )
        )

    hub.deliver(keys.ARM_STATUS.key(ROBOT, CAMERA), status(pc.epoch - 1))  # an earlier life's
    pc.step()
    assert pc._in_flight is not None and pc._in_flight[0] == 1  # still waiting for its own status
    assert counter(pc, "pomona_bad_messages_total", reason="unknown_command") == 1
    hub.deliver(keys.ARM_STATUS.key(ROBOT, CAMERA), status(pc.epoch))  # this life's
    pc.step()
    assert pc._in_flight is None
    pc.close()


def test_the_pose_consumer_waits_for_the_arms_own_estimate_of_the_pick():
    """Issue 29: a command is given up after accept_timeout_s unless accepted, then after the arm's own
    estimate (its "accepted" duration_s) plus command_margin_s: a long UR pick is never cut short. The
    command carries its send time, the commander's epoch and the robot's approach speed; so do heartbeats."""
    hub = FakeHub()
    commands = collect(hub, keys.ARM_COMMAND.any_key())
    beats = collect(hub, keys.ARM_HEARTBEAT.any_key())
    pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
    before = time.time_ns()
    hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(grasp_poses(0, [[0.0, 0.0, 0.6]])))
    pc.step()
    cmd = codec.decode(commands[0][1], m.ArmCommand)
    assert before <= cmd.sent_ns <= time.time_ns() and cmd.approach_speed_m_s == pc.cfg.arm.approach_speed_m_s
    assert codec.decode(beats[0][1], m.ArmHeartbeat).header.epoch == pc.epoch
    sent = time.monotonic()
    assert pc._in_flight[2] == pytest.approx(sent + pc.cfg.accept_timeout_s, abs=0.5)
    accepted = m.ArmStatus(
        header=m.make_header(m.ArmStatus.SCHEMA, ROBOT, CAMERA, 1, time.time_ns(), epoch=pc.epoch),
        command_id=1,
        state="accepted",
        duration_s=30.0,  # a long pick at the shipped UR timing
    )
    hub.deliver(keys.ARM_STATUS.key(ROBOT, CAMERA), codec.encode(accepted))
    pc.step()
    assert pc._in_flight[2] == pytest.approx(time.monotonic() + 30.0 + pc.cfg.command_margin_s, abs=0.5)
    pc.close()


def test_one_gripper_description_for_the_pose_consumer_the_simulated_arm_and_the_ur():
    """Issue 29: services.runtime.gripper.ArmSpec is the one description; the pose consumer no longer
    imports the simulated arm's judge; the shipped config files spell the same robot twice."""
    import ast
    import tomllib
    from pathlib import Path

    from services.pose_consumer.config import PoseConsumerConfig

    root = Path(__file__).resolve().parents[1]
    for path in (root / "services" / "pose_consumer").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith("services.arm_controller"), path
    assert PoseConsumerConfig().arm == ArmControllerConfig().spec == ArmSpec()
    arm = tomllib.loads((root / "deploy" / "config" / "arm_controller.toml").read_text())["spec"]
    pc = tomllib.loads((root / "deploy" / "config" / "pose_consumer.toml").read_text())["arm"]
    assert arm == pc
