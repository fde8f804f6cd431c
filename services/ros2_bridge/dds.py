"""The bridge as a real ROS 2 node (``transport = "rclpy"``): rclpy through whichever RMW is installed.

For robot cells that run DDS (Fast DDS or Cyclone, every distribution's default), where rmw_zenoh's keys
on Pomona's router are not seen. ROS 2 Kilted installs from PyPI (the ``ros2`` extra: rclpy with Fast
DDS); PyPI has no ``tf2_msgs`` wheel, ``deploy/ros2/build_tf2_msgs.sh`` builds it into the venv.

The messages are the same ``rosbags`` objects the rmw_zenoh path sends (``convert.py``): each is
serialised to CDR once and handed to rclpy as a serialised message (``Publisher.publish(bytes)``), so
the two transports put the same bytes on the wire; ``tests/test_ros2_golden.py`` checks those bytes
against rclpy's own ``serialize_message``. The node neither spins nor serves parameters: it only
publishes, from the service loop's one thread.
"""

from __future__ import annotations

import importlib

from services.ros2_bridge import keys as rk
from services.ros2_bridge.convert import RosTypes
from services.runtime.ros2_env import rclpy_missing


class Ros2UnavailableError(ValueError):
    """rclpy or a message package is missing (a ValueError: the service says it and exits 2)."""


def message_class(msgtype: str):
    """rclpy's class of ``pkg/msg/Name``; Ros2UnavailableError naming the package when it is missing."""
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        hint = "deploy/ros2/build_tf2_msgs.sh .venv" if pkg == "tf2_msgs" else "pip install -e '.[ros2]'"
        raise Ros2UnavailableError(f"ROS 2 message package {pkg} is not installed ({hint})") from None


def qos_profile(q: rk.RosQos):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=q.depth,
        reliability=ReliabilityPolicy.RELIABLE if q.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if q.transient_local else DurabilityPolicy.VOLATILE,
    )


class RclpyPublisher:
    def __init__(self, node: RclpyNode, name: str, msgtype: str, qos: rk.RosQos) -> None:
        self.node = node
        self.msgtype = msgtype
        self.fq_name = rk.fully_qualified(node.namespace, name)
        self.key = f"DDS topic rt{self.fq_name} ({node.rmw})"  # what the log line names
        self.qos = qos
        self._pub = node.node.create_publisher(message_class(msgtype), self.fq_name, qos_profile(qos))

    def publish(self, msg) -> int:
        """Serialise (CDR) and publish one message; returns the payload's size in bytes."""
        payload = self.node.types.serialize(msg, self.msgtype)
        self._pub.publish(payload)
        return len(payload)

    def close(self) -> None:
        self.node.node.destroy_publisher(self._pub)


class RclpyNode:
    """A ROS 2 node of its own rclpy context in ``domain_id``, publishing only."""

    def __init__(self, types: RosTypes, domain_id: int, namespace: str, name: str) -> None:
        missing = rclpy_missing()
        if missing:
            raise Ros2UnavailableError(missing)
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        self.types = types
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.context = rclpy.Context()
        # The service's own SIGTERM/SIGINT handlers stay: rclpy installs none.
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(
            name,
            namespace=self.namespace,
            context=self.context,
            start_parameter_services=False,
            enable_rosout=False,
        )
        self.rmw = rclpy.get_rmw_implementation_identifier()
        self.publishers: list[RclpyPublisher] = []

    def publisher(self, name: str, msgtype: str, qos: rk.RosQos = rk.DEFAULT_PROFILE) -> RclpyPublisher:
        pub = RclpyPublisher(self, name, msgtype, qos)
        self.publishers.append(pub)
        return pub

    def close(self) -> None:
        for pub in self.publishers:
            pub.close()
        self.publishers.clear()
        self.node.destroy_node()
        self.context.try_shutdown()


DISCOVERY_RANGES = ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")


def gid_bytes(gid) -> bytes:
    """A publisher GID as bytes (rclpy gives a dict with ``data``, or a list of ints), trailing zeros cut."""
    if isinstance(gid, dict):
        gid = gid.get("data")
    try:
        return bytes(gid or b"").rstrip(b"\0")
    except (TypeError, ValueError):
        return b""


class PublisherFilter:
    """Whether a message's publisher is the configured camera: its GID is one of ``gids`` (hex), or a
    publisher of the topic that the ROS graph names as one of ``nodes``. An unknown GID looks the
    graph up again at most once a second (a flood of foreign messages costs one lookup a second)."""

    def __init__(self, listener: RclpyListener, nodes: list[str], gids: list[str]) -> None:
        self.listener = listener
        self.nodes = {"/" + n.strip("/") for n in nodes if n.strip("/")}
        self.gids = {bytes.fromhex(g.replace(":", "").replace(".", "")).rstrip(b"\0") for g in gids}
        self.anyone = not self.nodes and not self.gids
        self._known: dict[str, set[bytes]] = {}
        self._looked: dict[str, float] = {}

    def __call__(self, topic: str, gid: bytes) -> bool:
        import time

        if self.anyone or (gid and gid in self.gids):
            return True
        if not gid or not self.nodes:
            return False
        known = self._known.setdefault(topic, set())
        if gid not in known and time.monotonic() - self._looked.get(topic, -1e9) >= 1.0:
            self._looked[topic] = time.monotonic()
            found = self.listener.publisher_gids(topic)
            known |= {g for g, node in found.items() if node in self.nodes}
        return gid in known


class RclpyListener:
    """A ROS 2 node of its own rclpy context that only subscribes, spun on its own thread. Each callback
    gets the serialised message (CDR bytes, ``raw=True``): the caller decodes it (``rosbags``), as the
    rmw_zenoh path does. Subscribe first, then :meth:`start`."""

    def __init__(self, domain_id: int, name: str, discovery_range: str = "") -> None:
        missing = rclpy_missing()
        if missing:
            raise Ros2UnavailableError(missing)
        import os
        import threading

        if discovery_range:  # read by rcl when the context starts: this process's nodes only
            if discovery_range not in DISCOVERY_RANGES:
                raise Ros2UnavailableError(f"discovery range {discovery_range!r}: one of {DISCOVERY_RANGES}")
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery_range

        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(
            name, context=self.context, start_parameter_services=False, enable_rosout=False
        )
        self.rmw = rclpy.get_rmw_implementation_identifier()
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="rclpy-listener", daemon=True)

    def subscribe(self, topic: str, msgtype: str, qos: rk.RosQos, on_bytes, on_incompatible=None) -> None:
        """``on_bytes(data, publisher_gid)`` (the GID's bytes, b"" when the RMW gives none);
        ``on_incompatible()``: a publisher of the topic whose QoS cannot match this subscription's."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        events = SubscriptionEventCallbacks(
            incompatible_qos=(lambda _event: on_incompatible()) if on_incompatible else None
        )

        def with_info(data, info) -> None:
            on_bytes(data, gid_bytes(info.get("publisher_gid") if isinstance(info, dict) else None))

        self.node.create_subscription(
            message_class(msgtype), topic, with_info, qos_profile(qos), raw=True, event_callbacks=events
        )

    def publisher_gids(self, topic: str) -> dict[bytes, str]:
        """GID -> fully qualified node name of every publisher of ``topic`` the graph knows now."""
        out = {}
        for ep in self.node.get_publishers_info_by_topic(topic):
            ns = ep.node_namespace.rstrip("/")
            out[gid_bytes(ep.endpoint_gid)] = f"{ns}/{ep.node_name}"
        return out

    def start(self) -> None:
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.1)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        self._executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
