"""The monitor's state on a FakeBus: accounting, latency, live instances, the overlay picture."""

from __future__ import annotations

import time

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.monitor.state import MonitorState
from services.runtime import geometry
from services.runtime.bus import FakeBus

R, C = "harvester1", "cam0"


def header(schema: str, fid: int, age_s: float = 0.2) -> m.Header:
    now = time.time_ns()
    stamp = now - int(age_s * 1e9)
    trail = [m.StageStamp(stage="recognition", instance="r-0", recv_ns=stamp + 10**7, pub_ns=stamp + 10**8)]
    return m.make_header(schema, R, C, fid, stamp, trail)


def frame(fid: int) -> m.Frame:
    return m.Frame(
        header=header(m.Frame.SCHEMA, fid),
        color=np.full((120, 160, 3), 40, np.uint8),
        depth=np.full((120, 160), 800, np.uint16),
        intrinsics=m.CameraIntrinsics(fx=150.0, fy=150.0, cx=80.0, cy=60.0, width=160, height=120),
    )


def detections(fid: int) -> m.Detections:
    mask = np.zeros((120, 160), bool)
    mask[40:60, 70:90] = True
    inst = m.Instance(
        box_xyxy=np.array([70, 40, 90, 60], np.float32), score=0.9, mask=m.PackedMask.from_full(mask)
    )
    return m.Detections(
        header=header(m.Detections.SCHEMA, fid), image_width=160, image_height=120, instances=[inst]
    )


def grasps(fid: int) -> m.GraspPoses:
    c = np.array([0.0, 0.0, 0.8], np.float32)
    g = m.Grasp(
        detection_index=0,
        centre_m=c,
        radius_m=0.04,
        position_m=c - np.array([0, 0, 0.04], np.float32),
        T_camera_grasp=geometry.T_camera_grasp(c - np.array([0, 0, 0.04]), 0.0, 0.0),
    )
    return m.GraspPoses(header=header(m.GraspPoses.SCHEMA, fid), grasps=[g])


def camera_status(next_frame_id: int, camera: str = C) -> bytes:
    """The camera's own count (ids 0..next_frame_id - 1 sent): what confirms its life to a ledger."""
    h = m.make_header(m.CameraStatus.SCHEMA, R, camera, next_frame_id, time.time_ns())
    return codec.encode(m.CameraStatus(header=h, frames_sent=next_frame_id))


def test_snapshot_counts_frames_latency_and_instances():
    bus = FakeBus()
    state = MonitorState(bus, R, C)
    token = bus.declare_token(keys.liveliness_key(R, "recognition", "recognition-0"))
    for fid in range(4):
        bus.put(keys.FRAME, keys.FRAME.worker_key(R, C, "recognition-0"), codec.encode(frame(fid)))
        bus.put(keys.DETECTIONS, keys.DETECTIONS.key(R, C), codec.encode(detections(fid)))
        if fid == 2:
            drop = m.FrameDropped(
                header=header(m.FrameDropped.SCHEMA, fid), stage="cloud_processing", reason="no_depth"
            )
            bus.put(keys.DROPPED, keys.DROPPED.key(R, C), codec.encode(drop))
        else:
            bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(grasps(fid)))
    bus.put(keys.GRASPS, keys.GRASPS.key(R, C), b"\xc1 not msgpack")
    s = state.snapshot()
    assert s["frames"] == {"accounted": 4, "processed": 3, "dropped": 1, "lost": 0}
    assert s["drops_by_reason"] == {"cloud_processing:no_depth": 1}
    assert s["e2e_s"]["n"] == 3 and 0.15 < s["e2e_s"]["p50"] < 2.0
    assert abs(s["stages_s"]["recognition"] - 0.09) < 1e-6
    assert s["live"] == {"recognition": 1}
    assert s["grasps_valid"] == 3
    assert s["overlay_frame_id"] == 3
    assert state.bad["grasps:not_msgpack"] == 1
    token.close()
    assert state.snapshot()["live"] == {}


def test_a_replayed_session_shows_its_recorded_latency_not_its_age():
    bus = FakeBus()
    state = MonitorState(bus, R, C)
    old = grasps(0)
    old.header = header(m.GraspPoses.SCHEMA, 0, age_s=3600.0)  # recorded an hour ago, replayed now
    bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(old))
    assert state.snapshot()["e2e_s"]["p50"] == pytest.approx(0.1, abs=1e-6)  # capture to the last publish


def test_overlay_is_drawn_once_for_the_newest_frame():
    import cv2

    bus = FakeBus()
    state = MonitorState(bus, R, C)
    assert state.overlay_jpeg() is None
    bus.put(keys.FRAME, keys.FRAME.key(R, C), codec.encode(frame(7)))
    bus.put(keys.DETECTIONS, keys.DETECTIONS.key(R, C), codec.encode(detections(7)))
    bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(grasps(7)))
    fid, jpeg = state.overlay_jpeg()
    assert fid == 7 and state.overlay_jpeg()[1] is jpeg  # cached, not drawn again
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert img.shape == (120, 160, 3)
    plain = np.full((120, 160, 3), 40, np.uint8)
    assert np.abs(img[50, 80].astype(int) - plain[50, 80]).sum() > 40  # the mask is tinted
    assert img[40, 70].max() > 120 or img[41, 71].max() > 120  # the box edge is drawn


def test_frames_beyond_the_newest_few_are_never_decoded():
    bus = FakeBus()
    state = MonitorState(bus, R, C)
    for fid in range(20):
        bus.put(keys.FRAME, keys.FRAME.key(R, C), codec.encode(frame(fid)))
    assert [fid for _, fid in state._frames] == list(range(14, 20))
    assert state.snapshot()["overlay_frame_id"] == 19


def test_bounded_with_no_browser_polling():
    """Under systemd nobody may open the page for a season: the ledger still expires (frames without an
    outcome become lost, nothing piles up) and the latency window has a hard cap."""
    from services.monitor.state import MAX_POINTS

    bus = FakeBus()
    state = MonitorState(bus, R, C, lost_after_s=0.2, housekeep_s=0.05)
    try:
        bus.put(keys.CAMERA_STATUS, keys.CAMERA_STATUS.key(R, C), camera_status(1))
        for fid in range(0, 200, 2):  # every odd frame never gets an outcome
            bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(grasps(fid)))
        deadline = time.monotonic() + 20
        while state.ledger.totals().get("lost", 0) < 99 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert state.ledger.totals() == {"processed": 100, "lost": 99}  # no snapshot() was ever taken
        assert state.ledger.pending() == 0
    finally:
        state.close()
    # The hard cap, with no trimming at all (housekeeping never runs here): the newest MAX_POINTS stay.
    bus = FakeBus()
    state = MonitorState(bus, R, C, housekeep_s=3600.0)
    try:
        for n in (1, MAX_POINTS + 500):  # heard from its start, then its count
            bus.put(keys.CAMERA_STATUS, keys.CAMERA_STATUS.key(R, C), camera_status(n))
        for fid in range(MAX_POINTS + 500):
            bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(grasps(fid)))
        assert len(state._latency) == MAX_POINTS and len(state._processed_at) == MAX_POINTS
    finally:
        state.close()


def test_a_header_naming_another_camera_adds_no_ledger():
    bus = FakeBus()
    state = MonitorState(bus, R, C)
    try:
        for k in range(50):  # on this camera's key, each naming a camera of its own
            msg = grasps(k)
            msg.header.camera = f"cam-x{k}"
            bus.put(keys.GRASPS, keys.GRASPS.key(R, C), codec.encode(msg))
        assert state.bad["grasps:bad_input"] == 50
        assert len(state.ledgers._ledgers) == 1 and state.ledger.totals() == {}
    finally:
        state.close()
