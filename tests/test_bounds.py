"""Issue 30: what a hostile or buggy publisher can make a service keep is bounded, and what a bound refuses
is counted. One test per bound (docs/deploy.md's table), on the fake bus (logic in isolation)."""

from __future__ import annotations

import re
import time
from pathlib import Path

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.monitor.state import MonitorState
from services.pose_consumer.service import PoseConsumer
from services.recognition.config import RecognitionConfig
from services.recognition.service import Recognition
from services.runtime import bounds
from services.runtime import metrics as mn
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.camera_ledgers import CameraLedgers
from services.runtime.service import Evicted, Inbox, Incoming
from tests.test_services_fakebus import (
    CAMERA,
    ROBOT,
    FakeDasnet,
    collect,
    common,
    counter,
    frame_msg,
    one_view_config,
    started,
)


def dropped(frame_id: int, camera: str = CAMERA, stage: str = "recognition", reason: str = "no_fruit"):
    return m.FrameDropped(
        header=m.make_header(m.FrameDropped.SCHEMA, ROBOT, camera, frame_id, time.time_ns()),
        stage=stage,
        reason=reason,
    )


def test_names_are_key_chunks_and_must_be_the_key_s_own():
    h = m.make_header(m.Frame.SCHEMA, ROBOT, CAMERA, 1, 1)
    assert bounds.header_fault(h, keys.FRAME.key(ROBOT, CAMERA)) is None
    assert bounds.header_fault(h, keys.FRAME.worker_key(ROBOT, CAMERA, "r1")) is None
    assert "the key harvester1/cam1" in bounds.header_fault(h, keys.FRAME.key(ROBOT, "cam1"))
    for bad in ("", "a/b", "x" * 65, "cam*", "cam 0", "câm"):
        h.camera = bad
        assert bounds.header_fault(h, keys.FRAME.key(ROBOT, "cam0")) is not None, bad
    assert bounds.valid_name("cam_0-A") and bounds.valid_name("x" * 64)


def test_a_stage_refuses_a_header_that_disagrees_with_its_key_and_never_republishes_it():
    """A frame on harvester1's worker key naming robot "x" was republished under pomona/x/...: now it is
    bad_input, counted, and nothing is published anywhere for it."""
    hub = FakeHub()
    everything = collect(hub, "pomona/**")
    worker = FakeBus(hub)
    worker.declare_token(keys.liveliness_key(ROBOT, "cloud_processing", "c1"))
    rec = started(Recognition(RecognitionConfig(common=common("r1")), FakeBus(hub), model=FakeDasnet()))
    in_key = keys.FRAME.worker_key(ROBOT, CAMERA, "r1")
    for robot, camera in (("x", CAMERA), (ROBOT, "cam9"), (ROBOT, "bad/name")):
        msg = frame_msg(1)
        msg.header.robot, msg.header.camera = robot, camera
        hub.deliver(in_key, codec.encode(msg))
    rec.step()
    assert counter(rec, mn.BAD_MESSAGES, reason=mn.BAD_INPUT) == 3
    assert [k for k, _ in everything if not k.startswith(in_key)] == []
    hub.deliver(in_key, codec.encode(frame_msg(2)))  # and it carries on
    rec.step()
    assert [k for k, _ in everything if "detections" in k] == [
        keys.DETECTIONS.worker_key(ROBOT, CAMERA, "c1")
    ]


def test_a_shared_worker_serves_a_bounded_number_of_cameras():
    """Thousands of camera names, each on its own (matching) worker key: MAX_CAMERAS are served, the rest are
    counted too_many_cameras; the inbox's per-camera slots and the publishers stay bounded."""
    hub = FakeHub()
    worker = FakeBus(hub)
    worker.declare_token(keys.liveliness_key(ROBOT, "cloud_processing", "c1"))
    bus = FakeBus(hub)
    rec = started(Recognition(RecognitionConfig(common=common("r1")), bus, model=FakeDasnet()))
    payload = codec.encode(frame_msg(1, h=8, w=8))
    template = codec.decode(payload, m.Frame)
    n = 3_000
    for k in range(n):
        template.header.camera = f"c{k}"
        hub.deliver(keys.FRAME.worker_key(ROBOT, f"c{k}", "r1"), codec.encode(template))
        if k % 500 == 0:
            rec.drain_inbox()
    rec.drain_inbox()
    assert len(rec.cameras) == bounds.MAX_CAMERAS
    assert counter(rec, mn.BAD_MESSAGES, reason=mn.TOO_MANY_CAMERAS) == n - bounds.MAX_CAMERAS
    assert rec.inbox.count() <= bounds.MAX_CAMERAS + 1
    assert len({k for k, _ in bus.published}) <= 2 * bounds.MAX_CAMERAS  # detections + drops per camera


def test_bounded_names_make_room_only_from_idle_names():
    names = bounds.BoundedNames(max_names=2, idle_s=10.0)
    assert names.admit("a", now=0.0) and names.admit("b", now=1.0)
    assert not names.admit("c", now=5.0) and names.refused == 1  # both still in use
    assert names.admit("a", now=11.5)  # a keeps coming: it stays; b went quiet
    assert names.admit("c", now=12.0) and names.names() == ["a", "c"]


def test_the_pose_consumer_keeps_one_ledger_and_known_labels_whatever_the_headers_say():
    """20,000 FrameDropped on the real camera's key, each with its own camera, stage and reason, left 9,796
    pomona_frames_accounted_total series: now the other cameras are bad_input, and stage and reason
    labels are from fixed sets (else "other")."""
    hub = FakeHub()
    pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
    key = keys.DROPPED.key(ROBOT, CAMERA)
    for k in range(2_000):
        hub.deliver(key, codec.encode(dropped(k, camera=f"cam{k}", stage=f"s{k}", reason=f"r{k}")))
    for k in range(2_000):  # the real camera, with invented stage and reason names
        hub.deliver(key, codec.encode(dropped(k, stage=f"s{k}", reason=f"r{k}")))
    pc.step()
    assert counter(pc, mn.BAD_MESSAGES, reason=mn.BAD_INPUT) == 1999  # cam0 itself is the key's
    assert list(pc.ledgers._ledgers) == [CAMERA]
    series = [
        s.labels
        for fam in pc.metrics.registry.collect()
        if fam.name == mn.FRAMES_ACCOUNTED.removesuffix("_total")
        for s in fam.samples
        if s.name == mn.FRAMES_ACCOUNTED
    ]
    assert {(s["stage"], s["reason"]) for s in series if s["outcome"] == "dropped"} <= {
        ("recognition", "no_fruit"),
        ("other", "other"),
    }
    assert len(series) <= 3


def test_trail_stage_names_and_liveliness_services_are_known_labels():
    hub = FakeHub()
    pc = started(PoseConsumer(one_view_config(), FakeBus(hub)))
    from tests.test_services_fakebus import grasp_poses

    msg = grasp_poses(0, [[0.0, 0.0, 0.6]])
    msg.header.trail = [m.StageStamp(stage=f"st{k}", instance="i", recv_ns=1, pub_ns=2) for k in range(30)]
    hub.deliver(keys.GRASPS.key(ROBOT, CAMERA), codec.encode(msg))
    tokens = FakeBus(hub)
    for k in range(bounds.MAX_LIVE_TOKENS + 100):
        tokens.declare_token(keys.liveliness_key(ROBOT, f"svc{k}", "i"))
    pc.step()
    stages = {
        s.labels["stage"]
        for fam in pc.metrics.registry.collect()
        if fam.name == mn.STAGE_LATENCY
        for s in fam.samples
    }
    assert stages == {"other", "bus"}
    live = {
        s.labels["stage"]: s.value
        for fam in pc.metrics.registry.collect()
        if fam.name == mn.LIVE_INSTANCES
        for s in fam.samples
    }
    assert set(live) == {"other", "pose_consumer"} and live["other"] < bounds.MAX_LIVE_TOKENS
    assert counter(pc, mn.BAD_MESSAGES, reason=mn.TOO_MANY_TOKENS) >= 100


def test_the_arm_s_failure_reasons_are_a_bounded_label_set():
    pc = started(PoseConsumer(one_view_config(), FakeBus()))
    labels = {pc._arm_reason(f"reason{k}") for k in range(100)} | {pc._arm_reason("bad reason!")}
    assert len(labels) == mn.MAX_ARM_REASONS + 1 and mn.OTHER in labels


def test_camera_ledgers_take_only_their_cameras_or_a_bounded_number():
    fixed = CameraLedgers(cameras=("cam0",))
    assert fixed.resolve(dropped(1, camera="cam1").header, "dropped") is None
    assert fixed.refused == {mn.BAD_INPUT: 1} and list(fixed._ledgers) == []
    open_ = CameraLedgers(max_cameras=4)
    for k in range(100):
        open_.resolve(dropped(1, camera=f"c{k}").header, "dropped", "recognition", "no_fruit")
    assert len(open_._ledgers) == 4 and open_.refused == {mn.TOO_MANY_CAMERAS: 96}
    t0 = time.perf_counter()
    open_.expire()
    assert time.perf_counter() - t0 < 0.5  # 780 ms over 20,000 ledgers, before the heartbeat


def test_the_ledger_s_labels_are_from_fixed_sets():
    led = CameraLedgers(cameras=("cam0",), confirm_lives=False)
    for k in range(500):
        led.resolve(dropped(k).header, "dropped", f"s{k}", f"r{k}")
    assert led.for_camera("cam0").drops_by_reason() == {"other:other": 500}


def test_the_inbox_keeps_a_header_not_a_payload_for_what_it_evicts():
    inbox = Inbox(max_evicted=1024)
    inbox.channel("frames", latest=True, on_evicted=lambda item: None)
    big = frame_msg(0, h=480, w=640)
    for k in range(50):
        big.header.frame_id = k
        inbox.put("frames", Incoming(codec.decode(codec.encode(big), m.Frame), 0, "k"))
    evicted = inbox.take_evicted()
    assert len(evicted) == 49
    shell = evicted[0][1].message
    assert isinstance(shell, Evicted) and shell.header.frame_id == 0 and shell.type is m.Frame
    assert not hasattr(shell, "color") and not hasattr(shell, "depth") and not hasattr(shell, "intrinsics")
    assert shell.depth_scale_m == big.depth_scale_m  # scalars stay (a command's id, say)


def test_the_monitor_keeps_a_bounded_set_of_liveliness_tokens():
    hub = FakeHub()
    state = MonitorState(FakeBus(hub), ROBOT, CAMERA, housekeep_s=3600.0)
    try:
        tokens = FakeBus(hub)
        for k in range(bounds.MAX_LIVE_TOKENS + 10):
            tokens.declare_token(keys.liveliness_key(ROBOT, "recognition", f"i{k}"))
        assert len(state._live_keys) == bounds.MAX_LIVE_TOKENS
        assert state.bad[f"alive:{mn.TOO_MANY_TOKENS}"] == 10
        assert set(state.snapshot()["live"]) == {"recognition"}
    finally:
        state.close()


def test_every_drop_reason_a_stage_sends_is_a_known_label():
    """``report_drop(header, "<reason>")`` literals across services/: each is in DROP_REASONS (else its
    drops would be counted as "other" at the end of the line)."""
    root = Path(__file__).resolve().parents[1] / "services"
    said = set()
    for path in root.rglob("*.py"):
        said |= set(re.findall(r'report_drop\([^,]+,\s*"(\w+)"', path.read_text()))
    assert said and said <= mn.DROP_REASONS, said - mn.DROP_REASONS


def test_every_pipeline_stage_is_a_known_stage_label():
    from services.runtime.graph import load_pipeline

    spec = load_pipeline()
    assert set(spec.names()) | {o.name for o in spec.observers} <= mn.stage_labels()


def test_a_zenoh_session_keeps_a_bounded_number_of_publishers():
    from services.runtime import bus as bus_mod
    from services.runtime.config import BusConfig

    b = bus_mod.ZenohBus(BusConfig(mode="peer", connect=[], listen=[], shm_threshold_bytes=0))
    try:
        for k in range(bus_mod.MAX_PUBLISHERS + 50):
            b.put(keys.DROPPED, keys.DROPPED.key(ROBOT, f"c{k}"), b"x")
        assert len(b._publishers) == bus_mod.MAX_PUBLISHERS and b.publishers_undeclared == 50
        b.put(keys.DROPPED, keys.DROPPED.key(ROBOT, "c0"), b"x")  # an undeclared one comes back
    finally:
        b.close()
