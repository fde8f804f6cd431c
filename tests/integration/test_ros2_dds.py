"""The DDS path against a real ROS 2 stack: the bridge as an rclpy node (``transport = "rclpy"``), received
by an rclpy subscriber in its own process (``ros2_subscriber.py``, rclpy's own deserialisation) over Fast
DDS on the loopback, in a domain of its own. Each PoseArray is checked against the GraspPoses of its
frame (position within 1e-9, count exact), the markers' ids against the FruitTracks, /tf_static's QoS
(transient local) and its transform against T_base_camera. Skipped in one line without the wheels."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.ros2_bridge import convert
from services.runtime.bus import open_bus
from services.runtime.config import BusConfig
from services.runtime.ros2_env import rclpy_env, rclpy_missing
from tests.integration.conftest import REPO, child_env, free_port
from tests.integration.test_ros2_bridge import grasp_poses

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(rclpy_missing() is not None, reason=str(rclpy_missing())),
]


def test_domain() -> int:
    """A DDS domain of this test run (1..232 fit Fast DDS's default ports): runs side by side stay apart."""
    return 1 + (os.getpid() * 7 + time.monotonic_ns() // 1000) % 232


test_domain.__test__ = False


LOOPBACK_ONLY = {
    # Discovery on this host only; and Fast DDS through shared memory alone: with UDP even a localhost
    # participant joins its multicast group on every interface (an IGMP report went out on eth0 here).
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    "FASTDDS_BUILTIN_TRANSPORTS": "SHM",
}


def dds_env(domain_id: int) -> dict[str, str]:
    return rclpy_env(child_env(), domain_id) | LOOPBACK_ONLY


class RosSubscriber:
    """``ros2_subscriber.py`` in its own process; its JSON lines, read back."""

    def __init__(self, tmp_path: Path, domain_id: int) -> None:
        self.path = tmp_path / "ros2_received.jsonl"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.integration.ros2_subscriber", "--out", str(self.path)],
            cwd=REPO,
            env=dds_env(domain_id),
            stdout=subprocess.DEVNULL,
            stderr=open(tmp_path / "ros2_subscriber.log", "w"),  # noqa: SIM115
        )
        self.wait(lambda lines: any("ready" in x for x in lines), 60, "the rclpy subscriber")

    def lines(self) -> list[dict]:
        if not self.path.exists():
            return []
        text = self.path.read_text()
        return [json.loads(x) for x in text.splitlines()[: text.count("\n")]]  # complete lines only

    def messages(self, topic: str) -> list[dict]:
        return [x for x in self.lines() if x.get("topic") == topic]

    def graph(self) -> dict:
        g = [x["publishers"] for x in self.lines() if "publishers" in x]
        return g[-1] if g else {}

    def wait(self, what, timeout_s: float, why: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = what(self.lines())
            if got:
                return got
            if self.proc.poll() is not None:
                raise AssertionError(f"the rclpy subscriber exited {self.proc.returncode} waiting for {why}")
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {why}; last graph {self.graph()}")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def check_pose_arrays(received: list[dict], sent: dict[int, m.GraspPoses]) -> int:
    """Each received PoseArray equals the valid grasps of the GraspPoses with its stamp; returns poses."""
    by_stamp = {gp.header.stamp_ns: gp for gp in sent.values()}
    n = 0
    for pa in received:
        gp = by_stamp[pa["stamp_ns"]]
        want = [g.T_base_grasp for g in gp.grasps if g.valid and g.T_base_grasp is not None]
        assert pa["frame_id"] == "base_link"
        assert len(pa["poses"]) == len(want)
        for pose, T in zip(pa["poses"], want):
            np.testing.assert_allclose(pose[:3], T[:3, 3], rtol=0, atol=1e-9)
            from scipy.spatial.transform import Rotation

            R = Rotation.from_quat(pose[3:]).as_matrix()
            np.testing.assert_allclose(R, T[:3, :3], rtol=0, atol=1e-9)
        n += len(want)
    return n


def test_the_rclpy_bridge_reaches_a_real_ros2_subscriber(router_endpoint, tmp_path):
    """The bridge process alone (``transport = "rclpy"``), fed GraspPoses and FruitClouds on a router."""
    from services.launcher.observers import start_bridge

    domain = test_domain()
    sub = RosSubscriber(tmp_path, domain)
    env = child_env() | LOOPBACK_ONLY
    bridge, note = start_bridge(
        router_endpoint,
        tmp_path / "bridge.log",
        REPO,
        env,
        "harvester1",
        "cam0",
        domain,
        0,
        transport="rclpy",
    )
    bus = open_bus(BusConfig(connect=[router_endpoint]))
    try:
        assert "rclpy" in note
        # The node's name and its publishers are discovered separately: wait for both.
        sub.wait(
            lambda _: (
                (g := sub.graph()).get("grasps") == 1
                and g.get("fruits") == 1
                and "pomona_bridge" in g.get("nodes", [])
            ),
            60,
            "the bridge's node and publishers",
        )
        # The camera mounting, before any subscriber that joins later: /tf_static is transient local.
        from tests.proto_samples import samples

        T_mount = np.eye(4)
        T_mount[:3, 3] = [0.1, -0.2, 0.9]
        clouds = samples()["FruitClouds"]
        clouds.T_base_camera = T_mount
        clouds.header = m.make_header(m.FruitClouds.SCHEMA, "harvester1", "cam0", 0, time.time_ns())
        bus.put(keys.CLOUDS, keys.CLOUDS.key("harvester1", "cam0"), codec.encode(clouds))
        # Warm-up frames until the first arrives (DDS matching is asynchronous on both ends: one sent
        # before it may be lost), then frames that must all arrive, each once.
        sent: dict[int, m.GraspPoses] = {}
        k = 1000
        deadline = time.monotonic() + 60
        while not sub.messages("grasps"):
            assert time.monotonic() < deadline, "no PoseArray within 60 s"
            sent[k] = grasp_poses(k)
            bus.put(keys.GRASPS, keys.GRASPS.key("harvester1", "cam0"), codec.encode(sent[k]))
            k += 1
            time.sleep(0.2)
        for frame_id in range(5):
            sent[frame_id] = grasp_poses(frame_id)
            bus.put(keys.GRASPS, keys.GRASPS.key("harvester1", "cam0"), codec.encode(sent[frame_id]))
        want = sorted(sent[f].header.stamp_ns for f in range(5))

        def got_all(_):
            r = sub.messages("grasps")
            return r if set(want) <= {x["stamp_ns"] for x in r} else None

        received = sub.wait(got_all, 30, "the 5 PoseArrays")
        stamps = [x["stamp_ns"] for x in received]
        assert sorted(s for s in stamps if s in want) == want  # each of the 5, exactly once
        assert len(stamps) == len(set(stamps)) and len(received) <= len(sent)
        assert check_pose_arrays(received, sent) == 2 * len(received)  # two valid grasps in each

        g = sub.graph()
        if "tf_static" not in g:
            pytest.skip("tf2_msgs is not installed (deploy/ros2/build_tf2_msgs.sh): /tf_static not checked")
        (static,) = sub.wait(lambda _: sub.messages("tf_static"), 30, "/tf_static")
        (tf,) = static["transforms"]
        assert (tf["parent"], tf["child"]) == ("base_link", "camera_color_optical_frame")
        np.testing.assert_allclose(tf["xyz"], T_mount[:3, 3], atol=1e-12)
        assert g["tf_static_qos"] == [["pomona_bridge", "TRANSIENT_LOCAL", "RELIABLE"]]
        # A subscriber that joins now still gets the mounting (latched), and no /tf was sent.
        (tmp_path / "late").mkdir()
        late = RosSubscriber(tmp_path / "late", domain)
        try:
            (latched,) = late.wait(lambda _: late.messages("tf_static"), 30, "the latched /tf_static")
            assert latched == static
        finally:
            late.close()
        assert not sub.messages("tf")
    finally:
        bridge.terminate()
        try:
            assert bridge.wait(15) == 0, (tmp_path / "bridge.log").read_text()[-3000:]
        finally:
            if bridge.poll() is None:
                bridge.kill()
                bridge.wait(5)
            bus.close()
            sub.close()


@pytest.mark.slow
def test_pomona_up_ros2_dds_to_a_real_subscriber(tmp_path):
    """``pomona up --ros2 dds --frames N``: each PoseArray is the valid grasps of its frame's GraspPoses,
    each MarkerArray the fruits of its frame's FruitTracks (marker id = track id)."""
    from tests.integration.conftest import free_metrics_offset, require_models, wait_port

    require_models()
    domain = test_domain()
    sub = RosSubscriber(tmp_path, domain)
    port = free_port()
    frames = 8
    env = child_env() | LOOPBACK_ONLY
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--ros2",
            "dds",
            "--ros2-domain",
            str(domain),
            "--frames",
            str(frames),
            "--port",
            str(port),
            "--no-monitor",
            "--metrics-port",
            "0",
            "--metrics-offset",
            str(free_metrics_offset(22000)),
            "--log-dir",
            str(tmp_path / "logs"),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    session, subs = None, []
    try:
        wait_port(port, 60)
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        lock = threading.Lock()
        grasps: dict[int, m.GraspPoses] = {}
        tracks: dict[int, m.FruitTracks] = {}
        clouds: dict[int, m.FruitClouds] = {}

        def on(cls, into):
            def cb(sample) -> None:
                msg = codec.decode(sample.payload.to_bytes(), cls)
                with lock:
                    into[msg.header.frame_id] = msg

            return cb

        subs = [
            session.declare_subscriber(keys.GRASPS.any_key("harvester1", "cam0"), on(m.GraspPoses, grasps)),
            session.declare_subscriber(
                keys.FRUIT_TRACKS.any_key("harvester1", "cam0"), on(m.FruitTracks, tracks)
            ),
            session.declare_subscriber(keys.CLOUDS.any_key("harvester1", "cam0"), on(m.FruitClouds, clouds)),
        ]
        out, _ = up.communicate(timeout=400)
        assert up.returncode == 0, out[-4000:]
        assert f"ROS 2 bridge on domain {domain}" in out and "rclpy" in out
        with lock:
            sent, sent_tracks = dict(grasps), dict(tracks)
        assert sent, "no GraspPoses on the Pomona bus"
        received = sub.wait(
            lambda _: (r := sub.messages("grasps")) and len(r) >= len(sent) and r, 30, "every PoseArray"
        )
        assert len(received) == len(sent)  # one PoseArray per frame's GraspPoses, exactly
        assert check_pose_arrays(received, sent) > 0  # the models found apples: poses were compared
        by_stamp = {t.header.stamp_ns: t for t in sent_tracks.values()}
        fruits = sub.wait(
            lambda _: (r := sub.messages("fruits")) and len(r) >= len(sent_tracks) and r,
            30,
            "every MarkerArray",
        )
        assert len(fruits) == len(sent_tracks)
        for ma in fruits:
            first, *rest = ma["markers"]
            assert first["action"] == 3  # DELETEALL
            t = by_stamp[first["stamp_ns"]]
            spheres = [mk["id"] for mk in rest if mk["ns"] == convert.FRUIT_NS]
            labels = [mk["text"] for mk in rest if mk["ns"] == convert.LABEL_NS]
            assert spheres == [f.fruit_id for f in t.fruits]
            assert labels == [str(f.fruit_id) for f in t.fruits]
        if "tf_static" in sub.graph():
            # The mounting on /tf_static, sent again only when it changes (the row scene shakes the
            # camera: then with most frames), each with the stamp of the FruitClouds it came from.
            by_frame = sorted(clouds.values(), key=lambda c: c.header.frame_id)
            changes = [
                c
                for i, c in enumerate(by_frame)
                if i == 0 or not np.array_equal(c.T_base_camera, by_frame[i - 1].T_base_camera)
            ]
            mounts = {c.header.stamp_ns: c.T_base_camera for c in by_frame}
            statics = sub.wait(
                lambda _: (r := sub.messages("tf_static")) and len(r) >= len(changes) and r, 30, "/tf_static"
            )
            assert len(statics) == len(changes)
            for st in statics:
                (tf,) = st["transforms"]
                np.testing.assert_allclose(tf["xyz"], mounts[tf["stamp_ns"]][:3, 3], rtol=0, atol=1e-9)
            assert not sub.messages("tf")
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)
        for z in subs:
            z.undeclare()
        if session is not None:
            session.close()
        sub.close()
