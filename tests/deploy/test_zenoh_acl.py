"""The Zenoh topology in deploy/zenoh: every file loads, and the hardened router refuses rogue publishers.

Real zenoh sessions on 127.0.0.1: the hardened router (TLS with client certificates + access control)
runs in this process; the services' sessions are :class:`ZenohBus` objects opened from the shipped
hardened client configs, so the test covers exactly what a deployed service runs. Certificates are
issued at test time by the shipped make-certs.sh.
"""

from __future__ import annotations

import json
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
from services.launcher import hardened_acl
from services.runtime.bus import ZenohBus
from services.runtime.config import BusConfig
from services.runtime.geometry import T_camera_grasp, default_T_base_camera
from services.runtime.graph import load_pipeline
from tests.deploy.conftest import DEPLOY, REPO, child_env, free_port

pytestmark = pytest.mark.integration

ZENOH = DEPLOY / "zenoh"
HARDENED = ZENOH / "hardened"
ROBOT, CAMERA = "harvester1", "cam0"
SERVICES = load_pipeline().names()
# The camera/arm pair's own certificates and session configs (services/launcher/hardened_acl.py).
POSE_CONSUMER, ARM_CONTROLLER = (hardened_acl.common_name(s, CAMERA) for s in hardened_acl.PER_CAMERA)


def localize(
    name: str, tls_dir: Path, port: int, out_dir: Path, main_port: int = 0, src: Path = HARDENED
) -> Path:
    """A shipped hardened config (or one in ``src``) with the certificate folder and port of this test
    (``main_port``: where the second box's router finds the harvester box's)."""
    text = (src / f"{name}.json5").read_text()
    text = text.replace("/etc/pomona/tls", str(tls_dir))
    text = text.replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}")
    text = text.replace("tls/127.0.0.1:7447", f"tls/127.0.0.1:{port}")
    text = text.replace("tls/localhost:7447", f"tls/localhost:{port}")
    text = text.replace("tls/harvester-box:7447", f"tls/localhost:{main_port}")
    path = out_dir / f"{name}-{port}.json5"
    path.write_text(text)
    return path


class Net:
    """A hardened router and a way to open service sessions against it."""

    def __init__(self, tls_dir: Path, out_dir: Path, src: Path = HARDENED) -> None:
        from services.runtime.router import open_router

        self.tls_dir, self.out_dir, self.src = tls_dir, out_dir, src
        self.port = free_port()
        self.router = open_router(
            [], config_file=str(localize("router", tls_dir, self.port, out_dir, src=src))
        )
        self.buses: list[ZenohBus] = []

    def bus(self, name: str, port: int = 0) -> ZenohBus:
        """A session with ``name``'s certificate, to this router (or the router on ``port``)."""
        path = localize(name, self.tls_dir, port or self.port, self.out_dir, src=self.src)
        cfg = BusConfig(config_file=str(path))
        bus = ZenohBus(cfg)
        self.buses.append(bus)
        return bus

    def close(self) -> None:
        for b in self.buses:
            b.close()
        self.router.close()


@pytest.fixture
def net(tls_dir, tmp_path):
    n = Net(tls_dir, tmp_path)
    try:
        yield n
    finally:
        n.close()


class Inbox:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        with self._cond:
            self.items.append((key, payload))
            self._cond.notify_all()

    def wait_for(self, payload: bytes, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not any(p == payload for _, p in self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def payloads(self) -> list[bytes]:
        with self._cond:
            return [p for _, p in self.items]


def publish_until_seen(allowed, rogue, topic, inbox: Inbox, tag: bytes) -> None:
    """Rogue publishes first, then the allowed one; once the allowed sample arrived, give the rogue's
    (sent earlier) ample time to arrive too, so its absence means refusal, not slowness."""
    key = topic.key(ROBOT, CAMERA)
    good = b"allowed-" + tag
    for i in range(3):
        rogue.put(topic, key, b"rogue-" + tag + bytes([i]))
    deadline = time.monotonic() + 10
    while not inbox.wait_for(good, timeout_s=0.5):
        # The router may still be propagating the subscriber's declaration: publish again.
        allowed.put(topic, key, good)
        assert time.monotonic() < deadline, f"the allowed publisher's {topic.name} never arrived"
    for i in range(3, 6):
        rogue.put(topic, key, b"rogue-" + tag + bytes([i]))
    time.sleep(0.5)


def test_only_grasp_estimation_publishes_grasps(net):
    consumer = net.bus(POSE_CONSUMER)
    inbox = Inbox()
    consumer.subscribe(keys.GRASPS.any_key(ROBOT, "*"), inbox)
    grasp = net.bus("grasp_estimation")
    rogue = net.bus("recognition")  # a certified service, but not the one that may publish grasps
    # The rogue's session works: it may listen, so a refusal below is the access control's doing.
    rogue_inbox = Inbox()
    rogue.subscribe(keys.GRASPS.any_key(ROBOT, "*"), rogue_inbox)
    time.sleep(0.3)
    publish_until_seen(grasp, rogue, keys.GRASPS, inbox, b"grasps")
    got = inbox.payloads()
    assert b"allowed-grasps" in got
    assert not [p for p in got if p.startswith(b"rogue-")], "a rogue publisher's grasps got through"
    assert rogue_inbox.wait_for(b"allowed-grasps"), "the rogue's session could not even subscribe"


def test_only_pose_consumer_publishes_arm_commands(net):
    arm = net.bus(ARM_CONTROLLER)
    inbox = Inbox()
    arm.subscribe(keys.ARM_COMMAND.any_key(ROBOT, "*"), inbox)
    consumer = net.bus(POSE_CONSUMER)
    rogue = net.bus("grasp_estimation")  # may publish grasps, never arm commands
    time.sleep(0.3)
    publish_until_seen(consumer, rogue, keys.ARM_COMMAND, inbox, b"command")
    got = inbox.payloads()
    assert b"allowed-command" in got
    assert not [p for p in got if p.startswith(b"rogue-")], "a rogue publisher's arm commands got through"


def test_operator_certificate_cannot_command_the_arm(net):
    arm = net.bus(ARM_CONTROLLER)
    inbox = Inbox()
    arm.subscribe(keys.ARM_COMMAND.any_key(ROBOT, "*"), inbox)
    operator = net.bus("operator")
    consumer = net.bus(POSE_CONSUMER)
    time.sleep(0.3)
    publish_until_seen(consumer, operator, keys.ARM_COMMAND, inbox, b"op")
    assert not [p for p in inbox.payloads() if p.startswith(b"rogue-")]


def test_the_operator_rearms_and_a_rogue_cannot(net, tmp_path):
    """`pomona arm rearm --zenoh-config operator.json5` reaches the arm controller's subscription; the
    same re-arm from another identity (recognition), or the operator on the pose consumer's heartbeat
    key, is refused."""
    arm = net.bus(ARM_CONTROLLER)
    inbox = Inbox()
    arm.subscribe(keys.ARM_HEARTBEAT.any_key(ROBOT, "*"), inbox)
    rogue = net.bus("recognition")
    operator = net.bus("operator")
    time.sleep(0.3)

    def rogue_puts(tag: int) -> None:
        hb = m.ArmHeartbeat(
            header=m.make_header(m.ArmHeartbeat.SCHEMA, ROBOT, CAMERA, tag, time.time_ns()),
            sender="rogue",
            seq=tag,
            rearm=True,
        )
        rogue.put(keys.ARM_HEARTBEAT, keys.rearm_key(ROBOT, CAMERA), codec.encode(hb))
        rogue.put(keys.ARM_HEARTBEAT, keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), codec.encode(hb))
        hb.sender = "operator-on-the-heartbeat-key"
        operator.put(keys.ARM_HEARTBEAT, keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), codec.encode(hb))

    for i in range(3):
        rogue_puts(i)
    config = localize("operator", net.tls_dir, net.port, tmp_path)
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "arm", "rearm", "--zenoh-config", str(config),
         "--robot", ROBOT, "--camera", CAMERA, "--repeat-s", "2"],
        cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    for i in range(3, 6):
        rogue_puts(i)
    deadline = time.monotonic() + 5
    while not inbox.items and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    got = [(key, codec.decode(p, m.ArmHeartbeat)) for key, p in inbox.items]
    assert got, "the operator's re-arm never reached the arm controller"
    assert all(key == keys.rearm_key(ROBOT, CAMERA) for key, _ in got), [k for k, _ in got]
    assert all(hb.rearm and hb.sender.startswith("operator-") for _, hb in got), [hb.sender for _, hb in got]
    assert not [hb for _, hb in got if "rogue" in hb.sender or "heartbeat-key" in hb.sender]


def test_the_pose_consumer_cannot_put_the_rearm_key(net):
    """The pose consumer may put its heartbeats, on the exact heartbeat key: not the operator's re-arm key
    below it (the old rule ``.../arm/heartbeat/**`` let it re-arm the arm it commands)."""
    arm = net.bus(ARM_CONTROLLER)
    inbox = Inbox()
    arm.subscribe(keys.ARM_HEARTBEAT.any_key(ROBOT, "*"), inbox)
    consumer = net.bus(POSE_CONSUMER)
    operator = net.bus("operator")
    time.sleep(0.3)
    rearm = keys.rearm_key(ROBOT, CAMERA)
    for i in range(3):
        consumer.put(keys.ARM_HEARTBEAT, rearm, b"rogue-rearm" + bytes([i]))
    deadline = time.monotonic() + 10
    while not inbox.wait_for(b"operator-rearm", timeout_s=0.5):
        operator.put(keys.ARM_HEARTBEAT, rearm, b"operator-rearm")
        assert time.monotonic() < deadline, "the operator's re-arm never arrived"
    beat = keys.ARM_HEARTBEAT.key(ROBOT, CAMERA)
    while not inbox.wait_for(b"beat", timeout_s=0.5):  # its own heartbeats still pass
        consumer.put(keys.ARM_HEARTBEAT, beat, b"beat")
        assert time.monotonic() < deadline, "the pose consumer's heartbeat never arrived"
    for i in range(3, 6):
        consumer.put(keys.ARM_HEARTBEAT, rearm, b"rogue-rearm" + bytes([i]))
    time.sleep(0.5)
    got = [(k, p) for k, p in inbox.items]
    assert not [k for k, p in got if p.startswith(b"rogue-")], "the pose consumer put on the re-arm key"
    assert {k for k, p in got if p == b"operator-rearm"} == {rearm}
    assert {k for k, p in got if p == b"beat"} == {beat}


def test_arm_traffic_never_crosses_between_routers(tls_dir, tmp_path):
    """A second box's router, on its own certificate, joined to the harvester box's: its recognition
    worker's detections reach the harvester box, but arm commands and re-arms put on the second box
    never reach the arm controller, and the arm's status never leaves the harvester box."""
    from services.runtime.router import open_router

    main = Net(tls_dir, tmp_path)
    remote_port = free_port()
    remote_cfg = localize("router-remote", tls_dir, remote_port, tmp_path, main_port=main.port)
    assert "router-remote.key" in remote_cfg.read_text()
    remote = open_router([], config_file=str(remote_cfg))
    try:
        arm = main.bus(ARM_CONTROLLER)
        commands, heartbeats, detections = Inbox(), Inbox(), Inbox()
        arm.subscribe(keys.ARM_COMMAND.any_key(ROBOT, "*"), commands)
        arm.subscribe(keys.ARM_HEARTBEAT.any_key(ROBOT, "*"), heartbeats)
        main.bus("cloud_processing").subscribe(keys.DETECTIONS.any_key(ROBOT, "*"), detections)
        far_statuses = Inbox()
        main.bus("operator", port=remote_port).subscribe(keys.ARM_STATUS.any_key(ROBOT, "*"), far_statuses)
        far_consumer = main.bus(POSE_CONSUMER, port=remote_port)
        far_operator = main.bus("operator", port=remote_port)
        far_worker = main.bus("recognition", port=remote_port)
        status_putter = main.bus(ARM_CONTROLLER)
        deadline = time.monotonic() + 20
        while not detections.wait_for(b"far-detections", timeout_s=0.5):  # the routers are joined
            far_worker.put(keys.DETECTIONS, keys.DETECTIONS.key(ROBOT, CAMERA), b"far-detections")
            assert time.monotonic() < deadline, "the second box's detections never reached the harvester box"
        for _ in range(5):
            far_consumer.put(keys.ARM_COMMAND, keys.ARM_COMMAND.key(ROBOT, CAMERA), b"far-command")
            far_consumer.put(keys.ARM_HEARTBEAT, keys.ARM_HEARTBEAT.key(ROBOT, CAMERA), b"far-beat")
            far_operator.put(keys.ARM_HEARTBEAT, keys.rearm_key(ROBOT, CAMERA), b"far-rearm")
            status_putter.put(keys.ARM_STATUS, keys.ARM_STATUS.key(ROBOT, CAMERA), b"near-status")
            time.sleep(0.1)
        time.sleep(0.5)
        assert commands.payloads() == [], "an arm command crossed between the routers"
        assert heartbeats.payloads() == [], "a heartbeat or re-arm crossed between the routers"
        assert far_statuses.payloads() == [], "the arm's status crossed between the routers"
    finally:
        main.close()
        remote.close()


def test_a_rogue_cannot_announce_itself_as_a_worker(net):
    """A fake recognition token would be handed a share of the frames; only the real service may."""
    watcher = net.bus("camera_ingest")
    seen: dict[str, bool] = {}
    lock = threading.Lock()

    def on_live(key: str, alive: bool) -> None:
        with lock:
            seen[key] = alive

    watcher.watch_liveliness(keys.liveliness_pattern(ROBOT, "recognition"), on_live)
    rogue = net.bus("grasp_estimation")
    real = net.bus("recognition")
    rogue_key = keys.liveliness_key(ROBOT, "recognition", "rogue-0")
    real_key = keys.liveliness_key(ROBOT, "recognition", "recognition-0")
    # Keep the handles: a token whose handle is garbage-collected is undeclared.
    tokens = [rogue.declare_token(rogue_key), real.declare_token(real_key)]
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with lock:
            if seen.get(real_key):
                break
        time.sleep(0.05)
    time.sleep(0.5)
    with lock:
        assert seen.get(real_key), "the real recognition worker's token never arrived"
        assert rogue_key not in seen, "a rogue announced itself as a recognition worker"
    for tok in tokens:
        tok.close()


def test_no_client_certificate_no_session(net, tmp_path):
    """Mutual TLS: a node without a certificate from the Pomona CA cannot even connect."""
    import zenoh

    text = localize("operator", net.tls_dir, net.port, tmp_path).read_text()
    conf = zenoh.Config.from_json5(text)
    conf.insert_json5("transport/link/tls/connect_private_key", "null")
    conf.insert_json5("transport/link/tls/connect_certificate", "null")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{net.port}"]))
    plain.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain).close()


def fresh_grasps(frame_id: int) -> m.GraspPoses:
    """One valid grasp in the default workspace, captured now (the pose consumer rejects stale poses)."""
    now = time.time_ns()
    trail = [m.StageStamp(stage="camera_ingest", instance="camera_ingest-0", recv_ns=now, pub_ns=now)]
    header = m.make_header(m.GraspPoses.SCHEMA, ROBOT, CAMERA, frame_id, now, trail)
    pos = np.array([0.01, -0.02, 0.76])
    grasp = m.Grasp(
        detection_index=0,
        centre_m=np.array([0.01, -0.02, 0.8], np.float32),
        radius_m=0.04,
        position_m=pos.astype(np.float32),
        theta_rad=0.0,
        phi_rad=0.0,
        T_camera_grasp=T_camera_grasp(pos, 0.0, 0.0),
        T_base_grasp=default_T_base_camera() @ T_camera_grasp(pos, 0.0, 0.0),  # the camera's mounting
        method="pointnet",
        score=0.9,
    )
    return m.GraspPoses(header=header, grasps=[grasp])


def test_real_services_work_under_the_hardened_router(net, tmp_path):
    """The ACL allows everything the real services do: camera_ingest, pose_consumer and arm_controller
    run as processes on their hardened configs; the test plays a recognition worker and grasp estimation
    (with their certificates). Frames reach the worker the camera dispatched to; a grasp pose becomes an
    arm command and an arm status."""
    procs = []
    logs = []
    try:
        sessions = {"arm_controller": ARM_CONTROLLER, "pose_consumer": POSE_CONSUMER}
        for service in ("arm_controller", "pose_consumer", "camera_ingest"):
            cfg = localize(sessions.get(service, service), net.tls_dir, net.port, tmp_path)
            log = open(tmp_path / f"{service}.log", "w")  # noqa: SIM115 - closed below
            logs.append(log)
            args = [
                sys.executable,
                "-m",
                f"services.{service}",
                "--set",
                f'common.bus.config_file="{cfg}"',
                "--set",
                f'common.identity.instance="{service}-0"',
                "--set",
                f'common.identity.robot="{ROBOT}"',
            ]
            if service == "camera_ingest":
                args += [
                    "--set",
                    "rate_hz=4.0",
                    "--set",
                    "synthetic.width=320",
                    "--set",
                    "synthetic.height=240",
                    # A restarted camera's life: it says its gap once (frames/skipped), after its worker.
                    "--set",
                    "first_frame_id=20",
                    "--set",
                    "skipped_from_id=9",
                    "--set",
                    "first_worker_wait_s=60",
                ]
            if service == "arm_controller":
                args += ["--set", "sim.time_scale=0.05"]
            procs.append(
                subprocess.Popen(args, cwd=REPO, env=child_env(), stdout=log, stderr=subprocess.STDOUT)
            )
        operator = net.bus("operator")
        live: set[str] = set()
        operator.watch_liveliness(
            keys.liveliness_pattern(ROBOT, "*"),
            lambda key, alive: live.add(key.split("/")[-2]) if alive else live.discard(key.split("/")[-2]),
        )
        statuses, tracks, skipped = Inbox(), Inbox(), Inbox()
        operator.subscribe(keys.ARM_STATUS.any_key(ROBOT, "*"), statuses)
        operator.subscribe(keys.FRUIT_TRACKS.any_key(ROBOT, "*"), tracks)
        operator.subscribe(keys.FRAMES_SKIPPED.any_key(ROBOT, "*"), skipped)
        # The test's recognition worker: announces itself, takes the frames dispatched to it.
        worker = net.bus("recognition")
        frames = Inbox()
        worker.subscribe(keys.FRAME.worker_key(ROBOT, CAMERA, "recognition-0"), frames)
        token = worker.declare_token(keys.liveliness_key(ROBOT, "recognition", "recognition-0"))
        deadline = time.monotonic() + 60
        while not {"arm_controller", "pose_consumer", "camera_ingest"} <= live:
            dead = [p for p in procs if p.poll() is not None]
            assert not dead, (tmp_path / "arm_controller.log").read_text()[-2000:]
            assert time.monotonic() < deadline, f"services not live under the hardened router: {live}"
            time.sleep(0.1)
        while not frames.items:
            assert time.monotonic() < deadline, "no frame reached the dispatched recognition worker"
            time.sleep(0.1)
        frame = codec.decode(frames.items[0][1], m.Frame)
        assert frame.header.robot == ROBOT and frame.header.frame_id >= 20
        while not skipped.items:  # the camera may announce its skipped ids
            assert time.monotonic() < deadline, "the camera's frames/skipped never got through"
            time.sleep(0.1)
        gap = codec.decode(skipped.items[0][1], m.FramesSkipped)
        assert (gap.first_skipped_id, gap.last_skipped_id, gap.header.frame_id) == (9, 19, 20)
        grasp = net.bus("grasp_estimation")
        frame_id = 0
        while not statuses.items:
            grasp.put(keys.GRASPS, keys.GRASPS.key(ROBOT, CAMERA), codec.encode(fresh_grasps(frame_id)))
            frame_id += 1
            assert time.monotonic() < deadline, "a grasp pose never became an arm command and status"
            time.sleep(0.3)
        status = codec.decode(statuses.items[0][1], m.ArmStatus)
        assert status.state in ("accepted", "executing", "succeeded", "failed")
        # The pose consumer's fruit tracks pass the access control too.
        while not tracks.items:
            assert time.monotonic() < deadline, "the pose consumer's fruit tracks never got through"
            time.sleep(0.1)
        assert codec.decode(tracks.items[0][1], m.FruitTracks).header.robot == ROBOT
        token.close()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for log in logs:
            log.close()


def test_the_ros2_bridge_publishes_under_the_hardened_router_and_a_rogue_cannot(net, tmp_path):
    """The real bridge (in this process, on its hardened config) turns grasp estimation's GraspPoses into
    PoseArrays on rmw_zenoh's key, and its ROS graph tokens get through; a certified service that is not
    the bridge can neither put on a ROS topic nor announce itself as the bridge's node."""
    from services.ros2_bridge import convert
    from services.ros2_bridge import keys as rk
    from services.ros2_bridge.config import Ros2BridgeConfig
    from services.ros2_bridge.service import Ros2Bridge
    from services.runtime.config import CommonConfig, IdentityConfig

    observer = net.bus("operator")
    arrays, live = Inbox(), set()
    observer.subscribe(rk.topic_key_any_hash(0, "/pomona/grasps", convert.POSE_ARRAY), arrays)
    observer.watch_liveliness(
        f"{rk.ADMIN_SPACE}/0/**", lambda key, alive: live.add(key) if alive else live.discard(key)
    )
    bus_cfg = BusConfig(config_file=str(localize("ros2_bridge", net.tls_dir, net.port, tmp_path)))
    cfg = Ros2BridgeConfig(
        common=CommonConfig(identity=IdentityConfig(robot=ROBOT, camera=CAMERA, instance="b0"), bus=bus_cfg)
    )
    bridge = Ros2Bridge(cfg)
    runner = threading.Thread(target=bridge.run, daemon=True)
    runner.start()
    rogue = net.bus("grasp_estimation")
    try:
        deadline = time.monotonic() + 30

        def grasps_token():  # the node's token and its PoseArray publisher's (declared one after the other)
            node = any(k.endswith("/NN/%/%/pomona_bridge") for k in live)
            return (
                next((k for k in list(live) if "/MP/" in k and "%pomona%grasps" in k), None) if node else None
            )

        while grasps_token() is None:
            assert time.monotonic() < deadline, f"the bridge's tokens never got through: {live}"
            time.sleep(0.1)
        key = grasps_token()
        data_key = rk.topic_key(0, "/pomona/grasps", convert.POSE_ARRAY, key.split("/")[-2])
        fake_token = rogue.declare_token(f"{rk.ADMIN_SPACE}/0/{'ab' * 16}/0/0/NN/%/%/pomona_bridge")
        for i in range(3):
            rogue.session.put(data_key, b"rogue-" + bytes([i]))
        frame_id = 0
        while not arrays.items:
            rogue.put(keys.GRASPS, keys.GRASPS.key(ROBOT, CAMERA), codec.encode(fresh_grasps(frame_id)))
            frame_id += 1
            assert time.monotonic() < deadline, "no PoseArray through the hardened router"
            time.sleep(0.2)
        for i in range(3, 6):
            rogue.session.put(data_key, b"rogue-" + bytes([i]))
        time.sleep(0.5)  # the rogue's later puts, given the time the allowed ones took
        got = arrays.payloads()
        assert not [p for p in got if p.startswith(b"rogue-")], "a rogue's ROS 2 sample got through"
        pa = convert.RosTypes("jazzy").deserialize(got[0], convert.POSE_ARRAY)
        assert len(pa.poses) == 1
        assert not [k for k in live if "/abababab" in k], "a rogue announced itself as the bridge"
        fake_token.close()
    finally:
        bridge.stop()
        runner.join(10)


# -- static checks (no sessions) -----------------------------------------------------------------------


def test_hardened_routers_share_one_access_control():
    import zenoh

    blocks = [
        json.loads(zenoh.Config.from_json5((HARDENED / n).read_text()).get_json("access_control"))
        for n in ("router.json5", "router-remote.json5")
    ]
    assert blocks[0] == blocks[1]
    acl = blocks[0]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    granted: dict[str, set[str]] = {}
    subjects = {s["id"]: s.get("cert_common_names") for s in acl["subjects"]}
    for pol in acl["policies"]:
        for subject in pol["subjects"]:
            granted.setdefault(subject, set()).update(pol["rules"])
    import zenoh

    def covers(rule_id: str, key_expr: str) -> bool:
        rule = rules[rule_id]
        return (
            "ingress" in rule["flows"]
            and "put" in rule["messages"]
            and any(zenoh.KeyExpr(k).intersects(zenoh.KeyExpr(key_expr)) for k in rule["key_exprs"])
        )

    def putters(key_expr: str) -> set[str]:
        return {s for s, r in granted.items() if s != "routers" and any(covers(x, key_expr) for x in r)}

    # Exactly one service subject may put grasps; only the camera's own pose consumer may put its arm's
    # commands and heartbeats, and only its own arm controller its status.
    assert putters(keys.GRASPS.key(ROBOT, CAMERA)) == {"grasp_estimation"}
    for topic, service in ((keys.ARM_COMMAND, "pose_consumer"), (keys.ARM_HEARTBEAT, "pose_consumer"),
                           (keys.ARM_STATUS, "arm_controller")):  # fmt: skip
        assert putters(topic.key(ROBOT, CAMERA)) == {hardened_acl.subject_id(service, CAMERA)}, topic.name
        assert putters(topic.key(ROBOT, "cam1")) == set(), f"{topic.name}: the shipped rules are cam0's"
    assert subjects[hardened_acl.subject_id("pose_consumer", CAMERA)] == [POSE_CONSUMER]
    assert subjects["grasp_estimation"] == ["grasp_estimation"]
    assert rules["put_grasps"]["key_exprs"] == ["pomona/*/*/grasps/**"]
    # Only the camera says its skipped ids; the operator may put the re-arm key and nothing else.
    assert {s for s, r in granted.items() if "put_frames_skipped" in r and s != "routers"} == {
        "camera_ingest"
    }
    assert {s for s, r in granted.items() if "put_arm_rearm" in r and s != "routers"} == {"operator"}
    assert granted["operator"] == {"put_arm_rearm"} and subjects["operator"] == ["operator"]
    assert rules["put_arm_rearm"]["key_exprs"] == [keys.rearm_key("*", "*")]
    # The re-arm key is the operator's alone: no rule granted to anyone else covers it (the heartbeat
    # rule once did, as pomona/*/*/arm/heartbeat/**), and no arm traffic passes between routers.
    rearm = keys.rearm_key("*", "*")
    for subject, granted_rules in granted.items():
        if subject != "operator":
            assert not [r for r in granted_rules if covers(r, rearm)], f"{subject} may put the re-arm key"
    arm_keys = [t.any_key() for t in (keys.ARM_COMMAND, keys.ARM_STATUS, keys.ARM_HEARTBEAT)]
    assert not [r for r in granted["routers"] for k in arm_keys if covers(r, k)]
    assert "alive_arm_controller" not in granted["routers"]
    # One certificate per router: the second box's router has its own key, never the harvester box's.
    remote = (HARDENED / "router-remote.json5").read_text()
    assert "/etc/pomona/tls/router-remote.key" in remote and "/etc/pomona/tls/router.key" not in remote
    assert subjects["routers"] == ["pomona-router", "pomona-router-remote"]
    # Every service has a client config whose certificate is its own.
    for s in SERVICES:
        s = hardened_acl.common_name(s, CAMERA) if s in hardened_acl.PER_CAMERA else s
        text = (HARDENED / f"{s}.json5").read_text()
        assert f"/etc/pomona/tls/{s}.crt" in text and f"/etc/pomona/tls/{s}.key" in text
