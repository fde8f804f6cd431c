"""The bridge's loop: Pomona messages of one camera in, ROS 2 messages out (an observer, not a stage)."""

from __future__ import annotations

import logging

from proto.errors import DecodeError
from proto.v1 import keys
from services.ros2_bridge import convert
from services.ros2_bridge import keys as rk
from services.ros2_bridge.config import Ros2BridgeConfig
from services.ros2_bridge.rmw import RosNode, RosPublisher
from services.runtime.bus import Bus
from services.runtime.graph import topic_named
from services.runtime.image_transport import decompress
from services.runtime.metrics import ros2_bridge_counters
from services.runtime.service import Service

log = logging.getLogger("ros2_bridge")


class Ros2Bridge(Service):
    name = "ros2_bridge"

    def __init__(self, cfg: Ros2BridgeConfig, bus: Bus | None = None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.frame_limit = (cfg.common.max_frame_width, cfg.common.max_frame_height)
        self.types = convert.RosTypes(cfg.ros_distro)  # an unknown distro fails here: exit 2
        conv = convert.Converter(
            self.types,
            base_frame=cfg.base_frame,
            camera_frame=cfg.camera_frame,
            marker_lifetime_s=cfg.fruit_marker_lifetime_s,
            default_radius_m=cfg.default_fruit_radius_m,
        )
        static_tf = cfg.transport == "rclpy" and cfg.static_camera_mount
        self.translator = convert.Translator(conv, cfg.publish_tf, cfg.publish_images, static_tf)
        self.published, self.published_bytes, self.skipped = ros2_bridge_counters(self.metrics.registry)
        self.node = None  # RosNode (rmw_zenoh keys) or dds.RclpyNode
        self.pubs: dict[str, RosPublisher] = {}
        self.unavailable: set[str] = set()  # outputs whose message package is not installed (rclpy)

    def setup(self) -> None:
        c = self.cfg
        if c.transport == "rclpy":
            from services.ros2_bridge import dds

            self.node = dds.RclpyNode(self.types, c.domain_id, c.namespace, c.node_name)
            log.info(
                "ros2: node %s on %s, domain %d",
                self.node.node.get_fully_qualified_name(),
                self.node.rmw,
                c.domain_id,
            )
        elif c.transport == "zenoh":
            if self.types.type_hash(convert.POSE_ARRAY) == convert.NO_TYPE_HASH:
                # rmw_zenoh before Jazzy also has 24-byte GIDs and another attachment: not spoken here.
                raise ValueError(
                    f"ros2_bridge: ros_distro {c.ros_distro!r} has no type hashes; the zenoh transport speaks "
                    'rmw_zenoh of Jazzy or newer (for older distributions: transport = "rclpy")'
                )
            self.node = RosNode(self.bus, self.types, c.domain_id, c.namespace, c.node_name)
        else:
            raise ValueError(f"ros2_bridge: transport {c.transport!r} is not zenoh or rclpy")
        for what in self.translator.outputs():
            msgtype, attr = convert.OUTPUTS[what]
            name = getattr(c.topics, attr)
            if c.transport == "rclpy":
                qos = rk.STATIC_TF_PROFILE if what == "tf_static" else rk.DEFAULT_PROFILE
                try:
                    self.pubs[what] = self.node.publisher(name, msgtype, qos)
                except dds.Ros2UnavailableError as exc:
                    if msgtype != convert.TF_MESSAGE:
                        raise
                    # No tf2_msgs wheel exists: the rest still goes out; each left-out tf is counted.
                    log.warning("ros2: %s not published: %s", name, exc)
                    self.unavailable.add(what)
                    continue
            else:
                self.pubs[what] = self.node.publisher(name, msgtype)
            log.info("ros2: %s as %s on %s", self.pubs[what].fq_name, msgtype, self.pubs[what].key)
        for name in self.translator.inputs():
            topic = topic_named(name)
            # Frames: only the newest matters (images are big); the rest: every message, in order.
            self.subscribe(
                topic, topic.any_key(self.robot, self.camera), self._on_message, latest=topic is keys.FRAME
            )

    def teardown(self) -> None:
        if self.node is not None:
            self.node.close()
            self.node = None

    def _on_message(self, msg, key: str, recv_ns: int) -> None:
        topic = keys.topic_for_key(key)
        if topic is keys.FRAME:
            try:
                msg = decompress(
                    msg, self.frame_limit
                )  # a frame on its way to another box's worker is compressed
            except DecodeError as exc:
                self.skipped.labels(self.name, self.instance, exc.reason).inc()
                return
        sends, skipped = self.translator.feed(topic.name if topic else "", msg)
        for reason, n in skipped.items():
            self.skipped.labels(self.name, self.instance, reason).inc(n)
        for what, ros_msg in sends:
            if what in self.unavailable:
                self.skipped.labels(self.name, self.instance, "type_unavailable").inc()
                continue
            pub = self.pubs[what]
            n = pub.publish(ros_msg)
            self.published.labels(self.name, self.instance, pub.fq_name).inc()
            self.published_bytes.labels(self.name, self.instance, pub.fq_name).inc(n)
            self.metrics.count_out()
