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


class RclpyListener:
    """A ROS 2 node of its own rclpy context that only subscribes, spun on its own thread. Each callback
    gets the serialised message (CDR bytes, ``raw=True``): the caller decodes it (``rosbags``), as the
    rmw_zenoh path does. Subscribe first, then :meth:`start`."""

    def __init__(self, domain_id: int, name: str) -> None:
        missing = rclpy_missing()
        if missing:
            raise Ros2UnavailableError(missing)
        import threading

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
        """``on_incompatible()``: a publisher of the topic whose QoS cannot match this subscription's."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        events = SubscriptionEventCallbacks(
            incompatible_qos=(lambda _event: on_incompatible()) if on_incompatible else None
        )
        self.node.create_subscription(
            message_class(msgtype), topic, on_bytes, qos_profile(qos), raw=True, event_callbacks=events
        )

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
