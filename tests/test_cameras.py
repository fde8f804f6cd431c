"""Several camera/arm pairs on one harvester (issue 21), on the fake bus: shared workers keep one
latest slot per camera, the per-camera services listen to their own camera only, the launcher's tables
run the per-camera stages once per camera."""

from __future__ import annotations

import time

import numpy as np

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.launcher.processes import PipelineOptions, expected_instances
from services.launcher.stages import camera_names, per_camera
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from services.runtime.service import MAX_CAMERA_SLOTS, Stage, camera_of_key

ROBOT = "harvester1"


def frame(camera: str, frame_id: int) -> bytes:
    h, w = 8, 8
    return codec.encode(
        m.Frame(
            header=m.make_header(m.Frame.SCHEMA, ROBOT, camera, frame_id, time.time_ns()),
            color=np.zeros((h, w, 3), np.uint8),
            depth=np.zeros((h, w), np.uint16),
            intrinsics=m.CameraIntrinsics(fx=5.0, fy=5.0, cx=4, cy=4, width=w, height=h),
        )
    )


class _Recorder(Stage):
    """A stage that only records what it processed (the shared-worker logic, no model)."""

    name = "recognition"
    input_topic = keys.FRAME
    output_topic = None

    def __init__(self, hub: FakeHub) -> None:
        common = CommonConfig(identity=IdentityConfig(robot=ROBOT, camera="cam0", instance="r1"))
        super().__init__(common, FakeBus(hub))
        self.seen: list[tuple[str, int]] = []

    def process(self, message, recv_ns: int) -> None:
        self.seen.append((message.header.camera, message.header.frame_id))


def drops(hub: FakeHub) -> list[tuple[str, int, str]]:
    out: list[tuple[str, int, str]] = []

    def on(key: str, payload: bytes) -> None:
        d = codec.decode(payload, m.FrameDropped)
        out.append((d.header.camera, d.header.frame_id, d.reason))

    hub.subscribers.append((keys.DROPPED.any_key(), on))
    return out


def test_a_shared_worker_serves_every_camera_and_one_camera_never_replaces_another():
    hub = FakeHub()
    dropped = drops(hub)
    rec = _Recorder(hub)
    rec.start()
    try:
        # While the worker is busy: cam0's 1 and 2, cam1's 1. Latest per camera: cam0's 1 is stale
        # (replaced by its own 2), cam1's 1 stays.
        for cam, fid in (("cam0", 1), ("cam1", 1), ("cam0", 2)):
            hub.deliver(keys.FRAME.worker_key(ROBOT, cam, "r1"), frame(cam, fid))
        while rec.dispatch_inbox(0.0):
            pass
        assert sorted(rec.seen) == [("cam0", 2), ("cam1", 1)]
        assert dropped == [("cam0", 1, "stale")]
        # A frame sent to another worker is not this one's.
        hub.deliver(keys.FRAME.worker_key(ROBOT, "cam1", "r2"), frame("cam1", 2))
        rec.dispatch_inbox(0.0)
        assert ("cam1", 2) not in rec.seen
    finally:
        rec.close()


def test_invented_camera_names_past_the_cap_are_refused_and_counted():
    hub = FakeHub()
    dropped = drops(hub)
    rec = _Recorder(hub)
    rec.start()
    try:
        n = MAX_CAMERA_SLOTS + 20
        for k in range(n):
            hub.deliver(keys.FRAME.worker_key(ROBOT, f"x{k}", "r1"), frame(f"x{k}", 0))
        assert rec.inbox.count() <= MAX_CAMERA_SLOTS
        while rec.dispatch_inbox(0.0):
            pass
        # Every frame processed, reported stale, or refused past the cap (counted): none vanished.
        refused = rec.metrics.registry.get_sample_value(
            "pomona_bad_messages_total",
            {"service": rec.name, "instance": rec.instance, "reason": "too_many_cameras"},
        )
        assert refused == 20
        assert len(rec.seen) + len(dropped) + refused == n
        assert {r for _, _, r in dropped} <= {"stale"}
    finally:
        rec.close()


def test_camera_of_key():
    assert camera_of_key(keys.FRAME.worker_key(ROBOT, "cam3", "r1")) == "cam3"
    assert camera_of_key("other/x") == ""


def test_the_pose_consumer_and_the_arm_listen_to_their_own_camera_only():
    from services.arm_controller.config import ArmControllerConfig
    from services.arm_controller.service import ArmControllerService
    from services.pose_consumer.config import PoseConsumerConfig
    from services.pose_consumer.service import PoseConsumer

    hub = FakeHub()
    ident = IdentityConfig(robot=ROBOT, camera="cam1", instance="p1")
    pc = PoseConsumer(PoseConsumerConfig(common=CommonConfig(identity=ident)), FakeBus(hub))
    arm = ArmControllerService(
        ArmControllerConfig(common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera="cam1"))),
        FakeBus(hub),
    )
    pc.start()
    arm.start()
    try:
        subs = [k for k, _ in hub.subscribers]
        for topic in (keys.GRASPS, keys.DROPPED, keys.ARM_STATUS, keys.ARM_COMMAND, keys.ARM_HEARTBEAT):
            assert topic.any_key(ROBOT, "cam1") in subs
            assert topic.any_key(ROBOT, "*") not in subs
    finally:
        pc.close()
        arm.close()


def test_the_launcher_runs_per_camera_stages_once_per_camera():
    opts = PipelineOptions(cameras=camera_names(2))
    assert opts.camera_names() == ("cam0", "cam1")
    n = expected_instances(opts)
    assert n["pose_consumer"] == 2 and n["arm_controller"] == 2
    assert n["recognition"] == 1 and n["cloud_processing"] == 1 and n["grasp_estimation"] == 1
    assert per_camera("camera_ingest") and not per_camera("recognition")
    assert expected_instances(PipelineOptions())["pose_consumer"] == 1


def test_the_monitor_page_shows_each_camera():
    import asyncio

    from aiohttp.test_utils import TestClient, TestServer

    from services.monitor.state import MonitorState
    from services.monitor.web import make_app

    bus = FakeBus()
    states = {c: MonitorState(bus, ROBOT, c) for c in ("cam0", "cam1")}
    try:
        for cam, n in (("cam0", 2), ("cam1", 3)):
            said = m.make_header(m.CameraStatus.SCHEMA, ROBOT, cam, n, time.time_ns())
            status = m.CameraStatus(header=said, frames_sent=n)  # the camera's count: its life counts
            bus.put(keys.CAMERA_STATUS, keys.CAMERA_STATUS.key(ROBOT, cam), codec.encode(status))
            for k in range(n):
                h = m.make_header(m.GraspPoses.SCHEMA, ROBOT, cam, k, time.time_ns())
                bus.put(keys.GRASPS, keys.GRASPS.key(ROBOT, cam), codec.encode(m.GraspPoses(header=h)))

        async def ask():
            async with TestClient(TestServer(make_app(states))) as client:
                cams = await (await client.get("/api/cameras")).json()
                one = await (await client.get("/api/state")).json()
                two = await (await client.get("/api/state?camera=cam1")).json()
                missing = (await client.get("/api/state?camera=nope")).status
                page = await (await client.get("/")).text()
                return cams, one, two, missing, page

        cams, one, two, missing, page = asyncio.run(ask())
        assert cams == ["cam0", "cam1"]
        assert one["camera"] == "cam0" and one["frames"]["processed"] == 2
        assert two["camera"] == "cam1" and two["frames"]["processed"] == 3
        assert two["cameras"] == ["cam0", "cam1"]
        assert missing == 404
        assert 'id="camera"' in page
    finally:
        for st in states.values():
            st.close()


def test_per_camera_slots_are_served_in_turn_whatever_the_arrival_phase():
    """cam0's frames always arrive just before cam1's in each period, and each slot is replaced while
    the worker is busy: both cameras still get every other turn (a replaced frame keeps its slot's
    place in line)."""
    hub = FakeHub()
    rec = _Recorder(hub)
    rec.start()
    try:
        fid = 0
        for _ in range(6):  # one worker turn each: two periods of frames arrive while it works
            for _period in range(2):
                fid += 1
                for cam in ("cam0", "cam1"):
                    hub.deliver(keys.FRAME.worker_key(ROBOT, cam, "r1"), frame(cam, fid))
            rec.dispatch_inbox(0.0, max_items=1)
        cams = [c for c, _ in rec.seen]
        assert cams.count("cam0") == cams.count("cam1") == 3, cams
    finally:
        rec.close()
