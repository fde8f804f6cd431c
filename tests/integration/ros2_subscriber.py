"""A ROS 2 subscriber in its own process: rclpy from PyPI's wheels, the oracle of the DDS tests.

``python -m tests.integration.ros2_subscriber --out FILE [--namespace /]`` subscribes to the bridge's
topics (PoseArray, MarkerArray, /tf, /tf_static transient local) and writes one JSON line per message
(rclpy's own deserialisation), plus ``{"ready": ...}`` once subscribed and ``{"publishers": ...}`` each
time the graph's publisher counts or the /tf_static publisher's QoS change. Runs until SIGTERM. Start it
with ``ros2_env.rclpy_env`` (the domain) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSON lines, one per received message")
    p.add_argument("--namespace", default="/", help="the bridge's namespace (default /)")
    args = p.parse_args(argv)

    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from visualization_msgs.msg import MarkerArray

    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        TFMessage = None

    ns = args.namespace.rstrip("/")
    out = open(args.out, "w", buffering=1)  # noqa: SIM115 - line-buffered until the process ends
    lock = threading.Lock()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def write(obj) -> None:
        with lock:
            out.write(json.dumps(obj) + "\n")

    def stamp(h) -> int:
        return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec

    def on_poses(msg) -> None:
        poses = [
            [
                p.position.x,
                p.position.y,
                p.position.z,
                p.orientation.x,
                p.orientation.y,
                p.orientation.z,
                p.orientation.w,
            ]
            for p in msg.poses
        ]
        write(
            {
                "topic": "grasps",
                "stamp_ns": stamp(msg.header),
                "frame_id": msg.header.frame_id,
                "poses": poses,
            }
        )

    def on_markers(msg) -> None:
        ms = [
            {
                "ns": mk.ns,
                "id": mk.id,
                "type": mk.type,
                "action": mk.action,
                "stamp_ns": stamp(mk.header),
                "frame_id": mk.header.frame_id,
                "position": [mk.pose.position.x, mk.pose.position.y, mk.pose.position.z],
                "scale": [mk.scale.x, mk.scale.y, mk.scale.z],
                "text": mk.text,
            }
            for mk in msg.markers
        ]
        write({"topic": "fruits", "markers": ms})

    def on_tf(topic):
        def cb(msg) -> None:
            tfs = []
            for t in msg.transforms:
                tr, q = t.transform.translation, t.transform.rotation
                tfs.append(
                    {
                        "parent": t.header.frame_id,
                        "child": t.child_frame_id,
                        "stamp_ns": stamp(t.header),
                        "xyz": [tr.x, tr.y, tr.z],
                        "xyzw": [q.x, q.y, q.z, q.w],
                    }
                )
            write({"topic": topic, "transforms": tfs})

        return cb

    rclpy.init()
    node = rclpy.create_node("pomona_test_subscriber", start_parameter_services=False)
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(  # the depth: every change while running, not only the newest
        depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    topics = {"grasps": f"{ns}/pomona/grasps", "fruits": f"{ns}/pomona/fruits"}
    node.create_subscription(PoseArray, topics["grasps"], on_poses, reliable)
    node.create_subscription(MarkerArray, topics["fruits"], on_markers, reliable)
    if TFMessage is not None:
        topics |= {"tf": "/tf", "tf_static": "/tf_static"}
        node.create_subscription(TFMessage, "/tf", on_tf("tf"), reliable)
        node.create_subscription(TFMessage, "/tf_static", on_tf("tf_static"), latched)
    write(
        {"ready": True, "rmw": rclpy.get_rmw_implementation_identifier(), "tf2_msgs": TFMessage is not None}
    )
    last = None
    try:
        while not stop.is_set() and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
            graph = {k: node.count_publishers(t) for k, t in topics.items()}
            if TFMessage is not None:
                infos = node.get_publishers_info_by_topic("/tf_static")
                graph["tf_static_qos"] = [
                    [i.node_name, i.qos_profile.durability.name, i.qos_profile.reliability.name]
                    for i in infos
                ]
            graph["nodes"] = sorted(node.get_node_names())
            if graph != last:
                write({"publishers": graph})
                last = graph
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
