"""The ROS 2 bridge without a router: rmw_zenoh's keys, tokens, GID and attachment; RIHS01 hashes and CDR
through rosbags; Pomona -> ROS conversions decoded back; the service on the fake bus."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.ros2_bridge import convert
from services.ros2_bridge import keys as rk
from services.ros2_bridge.config import Ros2BridgeConfig
from services.ros2_bridge.service import Ros2Bridge
from services.runtime.bus import FakeBus, FakeHub
from services.runtime.config import CommonConfig, IdentityConfig
from tests.proto_samples import samples

# REP 2011's published vector (ros2/rosidl's type hash test): std_msgs/msg/String.
STRING_RIHS01 = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


@pytest.fixture(scope="module")
def types():
    return convert.RosTypes("jazzy")


def test_rihs01_of_std_msgs_string_is_the_published_vector(types):
    assert types.type_hash("std_msgs/msg/String") == STRING_RIHS01
    # Every type the bridge publishes has a hash of the same form; humble's rmw_zenoh writes none.
    for t in (
        convert.POSE_ARRAY,
        convert.MARKER_ARRAY,
        convert.TF_MESSAGE,
        convert.IMAGE,
        convert.CAMERA_INFO,
    ):
        h = types.type_hash(t)
        assert h.startswith("RIHS01_") and len(h) == 7 + 64
    assert convert.RosTypes("humble").type_hash(convert.POSE_ARRAY) == convert.NO_TYPE_HASH
    with pytest.raises(ValueError, match="not one rosbags knows"):
        convert.RosTypes("nodistro")


def test_key_expressions_and_liveliness_tokens_are_rmw_zenoh_s():
    assert rk.dds_type_name("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"
    assert (
        rk.topic_key(0, "/chatter", "std_msgs/msg/String", STRING_RIHS01)
        == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_RIHS01}"
    )
    assert rk.fully_qualified("", "pomona/grasps") == "/pomona/grasps"
    assert rk.fully_qualified("/h1/", "pomona/grasps") == "/h1/pomona/grasps"
    assert rk.fully_qualified("h1", "/tf") == "/tf"
    assert rk.topic_key(3, "/h1/pomona/grasps", "geometry_msgs/msg/PoseArray", "H").startswith(
        "3/h1/pomona/grasps/"
    )
    node = rk.NodeId(0, "aabbcc", 0, "/", "pomona_bridge")
    assert node.node_token() == "@ros2_lv/0/aabbcc/0/0/NN/%/%/pomona_bridge"
    tok = node.endpoint_token(1, rk.PUBLISHER, "/pomona/grasps", "geometry_msgs/msg/PoseArray", "RIHS01_ab")
    assert tok == (
        "@ros2_lv/0/aabbcc/0/1/MP/%/%/pomona_bridge/%pomona%grasps/geometry_msgs::msg::dds_::PoseArray_/"
        "RIHS01_ab/::,:,:,:,,"
    )
    ns = rk.NodeId(7, "aabbcc", 0, "/h1", "pomona_bridge")
    assert ns.node_token() == "@ros2_lv/7/aabbcc/0/0/NN/%/%h1/pomona_bridge"


def test_gid_and_attachment_layout():
    import xxhash

    g = rk.gid("@ros2_lv/0/z/0/1/MP/%/%/n/%t/T/H/::,:,:,:,,")
    h = xxhash.xxh3_128(b"@ros2_lv/0/z/0/1/MP/%/%/n/%t/T/H/::,:,:,:,,")
    low, high = h.intdigest() & (2**64 - 1), h.intdigest() >> 64
    assert g == struct.pack("<QQ", low, high)  # XXH3-128's low 64 bits first, as rmw_zenoh copies them
    att = rk.encode_attachment(7, 1_700_000_000_123_456_789, g)
    # zenoh-ext: int64 LE, int64 LE, then the GID as a sequence (LEB128 length 16, the bytes).
    assert att == struct.pack("<qq", 7, 1_700_000_000_123_456_789) + bytes([16]) + g
    assert rk.decode_attachment(att) == (7, 1_700_000_000_123_456_789, g)
    with pytest.raises(ValueError, match="not an rmw_zenoh attachment"):
        rk.decode_attachment(att[:10])
    with pytest.raises(ValueError, match="16 bytes"):
        rk.encode_attachment(1, 1, b"short")


def _grasp_poses() -> m.GraspPoses:
    s = samples()["GraspPoses"]
    g0 = s.grasps[0]
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)  # 90 degrees about z
    T1 = np.eye(4)
    T1[:3, :3] = rot
    T1[:3, 3] = [0.9, -0.2, 1.1]
    T2 = np.eye(4)
    T2[:3, 3] = [0.7, 0.3, 0.9]
    import dataclasses

    grasps = [
        dataclasses.replace(g0, detection_index=0, T_base_grasp=T1, radius_m=0.045),
        dataclasses.replace(g0, detection_index=1, T_base_grasp=T2, valid=False),
        dataclasses.replace(g0, detection_index=2, T_base_grasp=None),
        dataclasses.replace(g0, detection_index=3, T_base_grasp=T2, radius_m=0.035),
    ]
    return m.GraspPoses(header=s.header, grasps=grasps)


def test_pose_array_holds_the_valid_grasps_in_the_base_frame(types):
    c = convert.Converter(types, base_frame="base")
    gp = _grasp_poses()
    msg, skipped = c.pose_array(gp)
    assert skipped == {"invalid": 1, "no_base_pose": 1}
    data = types.serialize(msg, convert.POSE_ARRAY)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, as ROS 2 writes it
    back = types.deserialize(data, convert.POSE_ARRAY)
    assert back.header.frame_id == "base"
    assert back.header.stamp.sec * 10**9 + back.header.stamp.nanosec == gp.header.stamp_ns
    want = [g.T_base_grasp for g in gp.grasps if g.valid and g.T_base_grasp is not None]
    assert len(back.poses) == len(want) == 2
    for p, T in zip(back.poses, want):
        np.testing.assert_allclose(convert.T_from_pose(p), T, atol=1e-12)


def test_fruit_markers_carry_track_ids_and_grasp_radii(types):
    c = convert.Converter(types, base_frame="base", marker_lifetime_s=1.5)
    tracks = m.FruitTracks(
        header=_grasp_poses().header,
        fruits=[
            m.TrackedFruit(detection_index=0, fruit_id=12, position_m=np.array([0.8, 0.1, 1.05])),
            m.TrackedFruit(detection_index=9, fruit_id=40, position_m=np.array([0.6, 0.0, 1.0])),
        ],
    )
    back = types.deserialize(
        types.serialize(c.marker_array(tracks, _grasp_poses()), convert.MARKER_ARRAY), convert.MARKER_ARRAY
    )
    Marker = types.store.types["visualization_msgs/msg/Marker"]
    assert back.markers[0].action == Marker.DELETEALL
    spheres = [mk for mk in back.markers if mk.ns == convert.FRUIT_NS and mk.type == Marker.SPHERE]
    labels = [mk for mk in back.markers if mk.ns == convert.LABEL_NS]
    assert [mk.id for mk in spheres] == [12, 40] and [mk.text for mk in labels] == ["12", "40"]
    assert spheres[0].scale.x == pytest.approx(0.09)  # its grasp's sphere: radius 0.045
    assert spheres[1].scale.x == pytest.approx(2 * c.default_radius_m)  # no grasp with index 9
    assert (spheres[0].pose.position.x, spheres[0].pose.position.z) == (0.8, 1.05)
    assert spheres[0].lifetime.sec == 1 and spheres[0].lifetime.nanosec == 500_000_000
    assert spheres[0].header.frame_id == "base"


def test_tf_and_images(types):
    c = convert.Converter(types, base_frame="base_link", camera_frame="cam_optical")
    frame = samples()["Frame"]
    T = frame.T_base_camera if frame.T_base_camera is not None else np.eye(4)
    tf = types.deserialize(types.serialize(c.tf(T, 5), convert.TF_MESSAGE), convert.TF_MESSAGE)
    (ts,) = tf.transforms
    assert (ts.header.frame_id, ts.child_frame_id) == ("base_link", "cam_optical")
    q, tr = ts.transform.rotation, ts.transform.translation
    Tb = np.eye(4)
    from scipy.spatial.transform import Rotation

    Tb[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    Tb[:3, 3] = [tr.x, tr.y, tr.z]
    np.testing.assert_allclose(Tb, T, atol=1e-12)
    color, depth, info = c.images(frame)
    cb = types.deserialize(types.serialize(color, convert.IMAGE), convert.IMAGE)
    assert cb.encoding == "rgb8" and cb.step == 3 * cb.width
    np.testing.assert_array_equal(cb.data.reshape(cb.height, cb.width, 3), frame.color)
    db = types.deserialize(types.serialize(depth, convert.IMAGE), convert.IMAGE)
    assert db.encoding == "16UC1"
    mm = np.rint(frame.depth * (frame.depth_scale_m / 0.001)).astype(np.uint16)
    np.testing.assert_array_equal(db.data.view("<u2").reshape(db.height, db.width), mm)
    assert info is not None and info.k[0] == frame.intrinsics.fx and info.k[5] == frame.intrinsics.cy


def _bridge(hub: FakeHub, **kw) -> Ros2Bridge:
    cfg = Ros2BridgeConfig(
        common=CommonConfig(identity=IdentityConfig(robot="harvester1", camera="cam0", instance="b1")), **kw
    )
    svc = Ros2Bridge(cfg, FakeBus(hub))
    svc.start()
    return svc


def test_the_service_republishes_grasps_fruits_and_tf_on_the_fake_bus(types):
    hub = FakeHub()
    got: list[tuple[str, bytes]] = []
    hub.subscribers.append(("0/**", lambda k, p: got.append((k, p))))
    bridge = _bridge(hub)
    try:
        pub = FakeBus(hub)
        gp = _grasp_poses()
        pub.put(keys.GRASPS, keys.GRASPS.key("harvester1", "cam0"), codec.encode(gp))
        tracks = samples()["FruitTracks"]
        pub.put(keys.FRUIT_TRACKS, keys.FRUIT_TRACKS.key("harvester1", "cam0"), codec.encode(tracks))
        clouds = samples()["FruitClouds"]
        clouds.T_base_camera = np.eye(4)
        clouds.T_base_camera[2, 3] = 1.0
        nopose = samples()["FruitClouds"]  # no mounting known: counted, no tf
        pub.put(keys.CLOUDS, keys.CLOUDS.worker_key("harvester1", "cam0", "g1"), codec.encode(nopose))
        pub.put(keys.CLOUDS, keys.CLOUDS.worker_key("harvester1", "cam0", "g1"), codec.encode(clouds))
        pub.put(keys.GRASPS, keys.GRASPS.key("harvester1", "cam0"), b"not msgpack")  # counted, skipped
        bridge.step()
    finally:
        bridge.close()
    by_key = dict(got)
    pa_key = rk.topic_key(0, "/pomona/grasps", convert.POSE_ARRAY, types.type_hash(convert.POSE_ARRAY))
    assert pa_key in by_key
    back = types.deserialize(by_key[pa_key], convert.POSE_ARRAY)
    assert len(back.poses) == 2
    tf_key = rk.topic_key(0, "/tf", convert.TF_MESSAGE, types.type_hash(convert.TF_MESSAGE))
    tf = types.deserialize(by_key[tf_key], convert.TF_MESSAGE)
    assert tf.transforms[0].transform.translation.z == 1.0
    assert any(k.startswith("0/pomona/fruits/visualization_msgs::msg::dds_::MarkerArray_/") for k in by_key)
    # The graph: a node token and one per publisher, gone after close.
    assert not [t for t in hub.tokens if t.startswith(rk.ADMIN_SPACE)]
    seqs = [rk.decode_attachment(a)[0] for a in bridge.pubs["grasps"].sent_attachments]
    assert seqs == [1]
    reg = bridge.metrics.registry
    assert (
        reg.get_sample_value(
            "pomona_ros2_published_total",
            {"service": "ros2_bridge", "instance": "b1", "ros_topic": "/pomona/grasps"},
        )
        == 1
    )
    for reason in ("invalid", "no_base_pose", "no_camera_pose"):
        assert (
            reg.get_sample_value(
                "pomona_ros2_skipped_total", {"service": "ros2_bridge", "instance": "b1", "reason": reason}
            )
            == 1
        )
    bad = [
        s
        for mf in reg.collect()
        if mf.name == "pomona_bad_messages"
        for s in mf.samples
        if s.name.endswith("_total")
    ]
    assert sum(s.value for s in bad) == 1  # the undecodable payload


def test_tokens_while_running_and_images_when_asked(types):
    hub = FakeHub()
    got: list[tuple[str, bytes]] = []
    hub.subscribers.append(("5/**", lambda k, p: got.append((k, p))))
    bridge = _bridge(hub, publish_images=True, domain_id=5, namespace="h1")
    try:
        toks = sorted(t for t in hub.tokens if t.startswith(rk.ADMIN_SPACE))
        assert toks[0].startswith("@ros2_lv/5/") and "/NN/%/%h1/pomona_bridge" in toks[0]
        assert len(toks) == 1 + 6  # the node; grasps, fruits, tf, colour, depth, camera info
        frame = samples()["Frame"]
        FakeBus(hub).put(keys.FRAME, keys.FRAME.worker_key("harvester1", "cam0", "r1"), codec.encode(frame))
        bridge.step()
    finally:
        bridge.close()
    names = {"/".join(k.split("/")[1:-2]) for k, _ in got}  # <domain>/<name...>/<type>/<hash>
    assert names >= {
        "h1/pomona/color/image_raw",
        "h1/pomona/color/camera_info",
        "h1/pomona/aligned_depth/image_raw",
    }


def test_the_zenoh_transport_refuses_distributions_without_type_hashes():
    with pytest.raises(ValueError, match=r"humble.*no type hashes"):
        _bridge(FakeHub(), ros_distro="humble")
    with pytest.raises(ValueError, match="transport 'ddsx'"):
        _bridge(FakeHub(), transport="ddsx")


def test_without_rclpy_the_dds_transport_says_what_to_install(monkeypatch, capsys):
    import importlib.util

    from services.ros2_bridge import dds

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "rclpy" else real(name, *a)
    )
    from services.runtime import ros2_env

    assert (
        ros2_env.rclpy_missing() == ros2_env.INSTALL_HINT
        and "pip install -e '.[ros2]'" in ros2_env.INSTALL_HINT
    )
    with pytest.raises(dds.Ros2UnavailableError, match=r"pip install -e '\.\[ros2\]'"):
        _bridge(FakeHub(), transport="rclpy")
    from services.launcher import up

    parser = __import__("argparse").ArgumentParser()
    up.add_arguments(parser)
    assert up.run(parser.parse_args(["--ros2", "dds", "--frames", "1"])) == 2  # nothing started
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("pomona up --ros2 dds: ") and "[ros2]" in line
    assert parser.parse_args(["--ros2"]).ros2 == "zenoh"  # the default stays rmw_zenoh


def test_a_static_camera_mount_goes_out_once_per_change(types):
    tr = convert.Translator(convert.Converter(types), publish_tf=True, static_tf=True)
    assert "tf_static" in tr.outputs() and "tf" not in tr.outputs()
    clouds = samples()["FruitClouds"]
    clouds.T_base_camera = np.eye(4)
    sends = [tr.feed("clouds", clouds)[0] for _ in range(3)]
    assert [[w for w, _ in s] for s in sends] == [["tf_static"], [], []]
    clouds.T_base_camera = np.eye(4)
    clouds.T_base_camera[0, 3] = 0.01  # re-mounted
    ((what, msg),) = tr.feed("clouds", clouds)[0]
    assert what == "tf_static" and msg.transforms[0].transform.translation.x == 0.01


def test_the_rviz_config_shows_the_bridges_topics():
    import yaml

    from services.runtime.paths import REPO_ROOT as REPO

    rviz = yaml.safe_load((REPO / "deploy" / "ros2" / "pomona.rviz").read_text())
    cfg = Ros2BridgeConfig()
    manager = rviz["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == cfg.base_frame
    topics = {d["Class"].split("/")[-1]: d.get("Topic", {}).get("Value") for d in manager["Displays"]}
    assert topics["PoseArray"] == rk.fully_qualified(cfg.namespace, cfg.topics.grasps)
    assert topics["MarkerArray"] == rk.fully_qualified(cfg.namespace, cfg.topics.fruits)
    assert topics["Image"] == rk.fully_qualified(cfg.namespace, cfg.topics.color_image)
    assert "TF" in topics
    ns = next(d for d in manager["Displays"] if d["Class"].endswith("MarkerArray"))["Namespaces"]
    assert set(ns) == {convert.FRUIT_NS, convert.LABEL_NS}


@pytest.mark.skipif(
    __import__("importlib").util.find_spec("rclpy") is None, reason="ROS 2's rclpy is not installed"
)
def test_without_tf2_msgs_the_rclpy_bridge_sends_the_rest_and_counts_each_tf(monkeypatch):
    from services.ros2_bridge import dds

    real = dds.message_class

    def no_tf2(msgtype):
        if msgtype.startswith("tf2_msgs/"):
            raise dds.Ros2UnavailableError("ROS 2 message package tf2_msgs is not installed")
        return real(msgtype)

    monkeypatch.setattr(dds, "message_class", no_tf2)
    from tests.integration.test_ros2_dds import LOOPBACK_ONLY

    for k, v in LOOPBACK_ONLY.items():
        monkeypatch.setenv(k, v)
    hub = FakeHub()
    bridge = _bridge(hub, transport="rclpy", domain_id=200)
    try:
        assert set(bridge.pubs) == {"grasps", "fruits"} and bridge.unavailable == {"tf_static"}
        clouds = samples()["FruitClouds"]
        clouds.T_base_camera = np.eye(4)
        FakeBus(hub).put(
            keys.CLOUDS, keys.CLOUDS.worker_key("harvester1", "cam0", "g1"), codec.encode(clouds)
        )
        FakeBus(hub).put(keys.GRASPS, keys.GRASPS.key("harvester1", "cam0"), codec.encode(_grasp_poses()))
        bridge.step()
    finally:
        bridge.close()
    reg = bridge.metrics.registry
    labels = {"service": "ros2_bridge", "instance": "b1"}
    assert reg.get_sample_value("pomona_ros2_skipped_total", {**labels, "reason": "type_unavailable"}) == 1
    assert reg.get_sample_value("pomona_ros2_published_total", {**labels, "ros_topic": "/pomona/grasps"}) == 1
