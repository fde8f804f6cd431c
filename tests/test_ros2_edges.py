"""The ROS 2 camera's edge under hostile input (issue 45): every message is checked (size against the
camera's declared resolution, before any decoding; CameraInfo's K and D; the bytes against ``format``),
pairs need the same frame id, the first CameraInfo holds, only the configured publisher is the camera, and
whatever a message makes the source raise is counted, never fatal."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest

from services.camera_ingest import ros2_source as rs
from services.camera_ingest.ros2_source import Ros2Source, Ros2SourceConfig, UnusableMessageError
from services.camera_ingest.sources import MissedFrameError
from services.ros2_bridge.convert import RosTypes
from services.runtime.bus import FakeBus, FakeHub
from tests.test_ros2_source import Camera, now_ns

CFG = Ros2SourceConfig(timeout_s=0.05, max_width=32, max_height=24)
TYPES = RosTypes("jazzy")


def _source(hub, cfg=CFG):
    return Ros2Source(cfg, bus=FakeBus(hub))


def test_camera_info_with_15_coefficients_or_nan_is_counted_and_the_camera_runs_on():
    hub = FakeHub()
    src = _source(hub)
    cam = Camera(hub, CFG)
    t = now_ns()
    f = cam.frame(t)
    _, _, info = cam.convert.images(f)
    cam.info.publish(dataclasses.replace(info, d=np.zeros(15)))
    cam.info.publish(dataclasses.replace(info, d=np.array([0.1, np.nan, 0, 0, 0])))
    cam.info.publish(dataclasses.replace(info, k=np.array([np.inf, 0, 16, 0, 31, 12, 0, 0, 1.0])))
    with pytest.raises(MissedFrameError, match="camera_info"):
        src.read()
    assert src.rejected == {"camera_info": 3}
    cam.send(f)  # a good CameraInfo and a pair: the camera goes on
    raw = src.read()
    assert raw.intrinsics.distortion.shape == (5,)
    assert src.take_rejected() == {"camera_info": 3} and src.take_rejected() == {}
    src.close()


def test_an_image_larger_than_the_camera_declares_is_refused():
    hub = FakeHub()
    src = _source(hub)
    cam = Camera(hub, CFG)
    t = now_ns()
    cam.send(cam.frame(t, h=24, w=40))  # 40 wide on a 32-wide camera
    with pytest.raises(MissedFrameError, match="larger than the camera"):
        src.read()
    assert src.rejected["color_size"] == 1 and src.rejected["depth_size"] == 1
    assert src.rejected["camera_info"] == 1
    src.close()


def _compressed(data: bytes, fmt: str):
    from rosbags.typesys.stores.ros2_jazzy import (
        builtin_interfaces__msg__Time as Time,
    )
    from rosbags.typesys.stores.ros2_jazzy import (
        sensor_msgs__msg__CompressedImage as CompressedImage,
    )
    from rosbags.typesys.stores.ros2_jazzy import (
        std_msgs__msg__Header as Header,
    )

    return CompressedImage(Header(Time(0, 0), "f"), fmt, np.frombuffer(data, np.uint8))


def test_a_small_jpeg_declaring_2000x2000_is_refused_before_it_is_decoded(monkeypatch):
    import struct

    import cv2

    from services.runtime.image_transport import jpeg_size

    _ok, small = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))
    jpeg = bytearray(small.tobytes())
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5 : sof + 9] = struct.pack(">HH", 2000, 2000)  # a few hundred bytes declaring 2000x2000
    assert len(jpeg) < 1000 and jpeg_size(bytes(jpeg))[:2] == (2000, 2000)
    assert cv2.imdecode(np.frombuffer(bytes(jpeg), np.uint8), cv2.IMREAD_COLOR).shape == (2000, 2000, 3)
    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(1) or real(*a))  # a spy on the real one
    with pytest.raises(UnusableMessageError, match="larger than the camera") as err:
        rs.decode_compressed(_compressed(bytes(jpeg), "jpeg"), (640, 480))
    assert err.value.reason == "color_size" and calls == []
    _ok, small = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))
    assert rs.decode_compressed(
        _compressed(small.tobytes(), "rgb8; jpeg compressed bgr8"), (640, 480)
    ).shape == (
        48,
        64,
        3,
    )


@pytest.mark.parametrize(
    "ext, fmt",
    [(".png", "jpeg"), (".jpg", "png"), (".bmp", "png"), (".tiff", "jpeg"), (".webp", "jpeg")],
)
def test_a_compressed_image_must_be_what_its_format_says(ext, fmt):
    import cv2

    ok, data = cv2.imencode(ext, np.zeros((8, 8, 3), np.uint8))
    assert ok
    with pytest.raises(UnusableMessageError) as err:
        rs.decode_compressed(_compressed(data.tobytes(), fmt), (640, 480))
    assert err.value.reason == "color_format"


def test_an_unexpected_error_in_a_callback_is_counted_not_raised():
    hub = FakeHub()
    src = _source(hub)
    cam = Camera(hub, CFG)
    _, _, info = cam.convert.images(cam.frame(now_ns()))

    def boom(_msg):
        raise RuntimeError("a bug, or an input nobody thought of")

    payload = TYPES.serialize(info, rs.CAMERA_INFO)
    src._guard(rs.CAMERA_INFO, boom)("k", payload)  # the callback rclpy and the bus run: it returns
    assert src.rejected == {"unusable": 1}
    src.close()


def test_camera_info_is_fixed_after_the_first_unless_changes_are_allowed():
    for allow, want in ((False, 30.0), (True, 99.0)):
        hub = FakeHub()
        src = _source(hub, dataclasses.replace(CFG, allow_camera_info_change=allow))
        cam = Camera(hub, CFG)
        t = now_ns()
        f = cam.frame(t)
        _, _, info = cam.convert.images(f)
        cam.info.publish(info)
        k = np.asarray(info.k, float).copy()
        k[0] = 99.0
        cam.info.publish(dataclasses.replace(info, k=k))  # a forged K
        cam.send(f, info=False)
        assert src.read().intrinsics.fx == want
        assert src.rejected == ({} if allow else {"camera_info_changed": 1})
        src.close()


def test_colour_and_depth_pair_only_with_the_same_frame_id():
    hub = FakeHub()
    src = _source(hub)
    cam = Camera(hub, CFG)
    t = now_ns()
    f = cam.frame(t)
    color, depth, info = cam.convert.images(f)
    cam.info.publish(info)
    cam.color.publish(color)
    forged = dataclasses.replace(depth, header=cam.convert.header(t, "somewhere_else"))
    cam.depth.publish(forged)  # the colour's stamp, another frame
    with pytest.raises(MissedFrameError, match="no colour\\+depth pair"):
        src.read()
    cam.depth.publish(depth)
    np.testing.assert_array_equal(src.read().depth, f.depth)
    src = _source(hub, dataclasses.replace(CFG, frame_id="camera_color_optical_frame"))
    cam.color.publish(dataclasses.replace(color, header=cam.convert.header(t, "other")))
    assert src.rejected == {"frame_id_mismatch": 1}
    src.close()


def test_unpaired_images_are_kept_undecoded_and_bounded():
    hub = FakeHub()
    src = _source(hub)
    cam = Camera(hub, CFG)
    t = now_ns()
    for i in range(20):
        color, _, _ = cam.convert.images(cam.frame(t + i * 100_000_000))
        cam.color.publish(color)
    assert len(src._color) == rs.KEEP and src.unpaired == 20 - rs.KEEP
    assert all(not isinstance(img, np.ndarray) for _, img in src._color.values())  # messages, not copies
    src.close()


def test_the_dds_camera_takes_messages_only_from_its_publisher():
    """Real rclpy on the loopback: a rogue node's CameraInfo is counted foreign_publisher, the camera's
    node (/camera/camera) is taken."""
    pytest.importorskip("rclpy")
    from services.runtime.ros2_env import rclpy_missing

    if rclpy_missing():
        pytest.skip(rclpy_missing())
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo

    domain = 120 + os.getpid() % 60
    cfg = dataclasses.replace(CFG, transport="rclpy", domain_id=domain)
    src = Ros2Source(cfg)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        rogue = rclpy.create_node("rogue", context=ctx, start_parameter_services=False)
        camera = rclpy.create_node("camera", namespace="/camera", context=ctx, start_parameter_services=False)
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {n: n.create_publisher(CameraInfo, cfg.camera_info_topic, qos) for n in (rogue, camera)}
        msg = CameraInfo(width=32, height=24, distortion_model="plumb_bob", d=[0.0] * 5)
        msg.k = [30.0, 0, 16, 0, 31.0, 12, 0, 0, 1]
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (src.rejected["foreign_publisher"] and src._info):
            pubs[rogue].publish(msg)
            good = CameraInfo(width=32, height=24, distortion_model="plumb_bob", d=[0.0] * 5)
            good.k = [31.0, 0, 16, 0, 31.0, 12, 0, 0, 1]
            pubs[camera].publish(good)
            time.sleep(0.2)
        assert src.rejected["foreign_publisher"] >= 1
        assert src._info is not None and src._info.fx == 31.0  # only the camera's, never the rogue's 30
    finally:
        src.close()
        ctx.try_shutdown()


def test_the_launcher_sets_the_discovery_range():
    from services.runtime.ros2_env import rclpy_env

    assert rclpy_env({}, 3)["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert (
        rclpy_env({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, 3)["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    )


def test_compressed_stream_end_to_end_on_the_fake_bus():
    import cv2

    hub = FakeHub()
    cfg = dataclasses.replace(CFG, color_compressed=True)
    src = _source(hub, cfg)
    cam = Camera(hub, cfg)
    pub = cam.node.publisher(cfg.color_topic, rs.COMPRESSED_IMAGE)
    t = now_ns()
    f = cam.frame(t)
    color, depth, info = cam.convert.images(f)
    _ok, png = cv2.imencode(".png", np.ascontiguousarray(f.color[:, :, ::-1]))
    msg = _compressed(png.tobytes(), "png")
    cam.info.publish(info)
    pub.publish(dataclasses.replace(msg, header=color.header))
    cam.depth.publish(depth)
    np.testing.assert_array_equal(src.read().color, f.color)
    src.close()
