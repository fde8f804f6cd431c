"""``pomona record --ros2 BAG`` on a real router: beside its MCAP file the recorder writes a rosbag2
directly, read back here by rosbags (``AnyReader``): a PoseArray per recorded GraspPoses with its valid
grasps, the fruit markers with their track ids, tf of the camera mounting."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.ros2_bridge.convert import T_from_pose
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from tests.integration.conftest import REPO, child_env
from tests.integration.test_ros2_bridge import grasp_poses
from tests.proto_samples import samples

pytestmark = pytest.mark.integration


def recorded(path) -> int:
    from services.recorder.mcap_io import read_messages

    n = 0
    try:
        for _ in read_messages(path):
            n += 1
    except Exception:  # a file still being written ends in an open chunk: what came before counts
        pass
    return n


def test_record_writes_a_rosbag2_that_rosbags_reads(router_endpoint, tmp_path):
    from rosbags.highlevel import AnyReader

    out, bag = tmp_path / "session.mcap", tmp_path / "bag"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "record",
            "--out",
            str(out),
            "--ros2",
            str(bag),
            "--connect",
            router_endpoint,
        ],
        cwd=REPO,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    bus = open_bus(BusConfig(connect=[router_endpoint]))
    sent: dict[int, m.GraspPoses] = {}
    try:
        # The recorder subscribes once it has created the bag: wait until a publisher of ours matches it.
        probe = bus.session.declare_publisher(keys.CLOUDS.worker_key("harvester1", "cam0", "g1"))
        deadline = time.monotonic() + 60
        while not probe.matching_status.matching:
            assert time.monotonic() < deadline and proc.poll() is None, "the recorder did not subscribe"
            time.sleep(0.05)
        for frame_id in range(4):
            gp = grasp_poses(frame_id)
            sent[gp.header.stamp_ns] = gp
            bus.put(keys.GRASPS, keys.GRASPS.key("harvester1", "cam0"), codec.encode(gp))
            tracks = samples()["FruitTracks"]
            tracks.header = m.make_header(
                m.FruitTracks.SCHEMA, "harvester1", "cam0", frame_id, gp.header.stamp_ns
            )
            bus.put(keys.FRUIT_TRACKS, keys.FRUIT_TRACKS.key("harvester1", "cam0"), codec.encode(tracks))
        clouds = samples()["FruitClouds"]
        clouds.T_base_camera = np.eye(4)
        clouds.T_base_camera[2, 3] = 1.25
        probe.put(codec.encode(clouds))
        probe.undeclare()
        # Stop once all 9 are in the MCAP file (flushed about every second; read up to its open end).
        deadline = time.monotonic() + 60
        while recorded(out) < 9:
            assert time.monotonic() < deadline, f"{recorded(out)} of 9 messages recorded"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, text
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        bus.close()
    assert f"ROS 2 bag {bag}: /pomona/fruits 4, /pomona/grasps 4, /tf 1" in text
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {
            "/pomona/grasps": "geometry_msgs/msg/PoseArray",
            "/pomona/fruits": "visualization_msgs/msg/MarkerArray",
            "/tf": "tf2_msgs/msg/TFMessage",
        }
        got: dict[str, list] = {}
        for c, _, raw in reader.messages():
            got.setdefault(c.topic, []).append(reader.deserialize(raw, c.msgtype))
    assert len(got["/pomona/grasps"]) == len(sent) == 4
    for pa in got["/pomona/grasps"]:
        gp = sent[pa.header.stamp.sec * 10**9 + pa.header.stamp.nanosec]
        want = [g.T_base_grasp for g in gp.grasps if g.valid]
        assert len(pa.poses) == len(want) == 2
        for p, T in zip(pa.poses, want):
            np.testing.assert_allclose(T_from_pose(p), T, rtol=0, atol=1e-9)
    ids = {
        mk.id
        for arr in got["/pomona/fruits"]
        for mk in arr.markers
        if mk.ns == "pomona_fruits" and mk.type == 2
    }
    assert ids == {f.fruit_id for f in samples()["FruitTracks"].fruits}
    (tf,) = got["/tf"]
    assert tf.transforms[0].transform.translation.z == 1.25
