"""rmw_zenoh's key expressions, liveliness tokens, GIDs and attachment: the one place they are spelled.

As rmw_zenoh_cpp writes them (its docs/design.md, ``liveliness_utils.cpp``, ``attachment_helpers.cpp``):

- a topic's data: ``<domain_id>/<fully qualified name without its leading and trailing slash>/<DDS type
  name>/<type hash>``, e.g. ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...``;
- liveliness tokens (the ROS graph: ``ros2 node list``, ``ros2 topic list`` see them):
  ``@ros2_lv/<domain_id>/<zenoh id>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node
  name>[/<topic>/<type>/<type hash>/<qos>]``, every ``/`` inside a name written ``%`` (an empty namespace
  or the root enclave ``/`` is ``%``);
- an entity's GID: XXH3-128 of its liveliness key, low 64 bits then high 64 bits, little-endian;
- each sample's attachment (zenoh-ext serialisation): int64 sequence number (from 1), int64 source
  timestamp (ns, system clock), the publisher's 16-byte GID as a sequence (length, then the bytes).
"""

from __future__ import annotations

from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Jazzy
# rmw_zenoh writes only what differs from its default QoS (reliable, volatile, keep last 10, no deadline,
# lifespan or liveliness lease): every field empty is the default profile.
DEFAULT_QOS = "::,:,:,:,,"


@dataclass(frozen=True)
class RosQos:
    """A publisher's ROS QoS (keep last ``depth``), as the DDS transport (``dds.py``) declares it."""

    reliable: bool = True
    transient_local: bool = False
    depth: int = 10


DEFAULT_PROFILE = RosQos()  # rmw's default profile: reliable, volatile, keep last 10 (DEFAULT_QOS above)
# rclpy's qos_profile_sensor_data: best effort matches a camera driver's reliable or best-effort publisher.
SENSOR_DATA_PROFILE = RosQos(reliable=False, depth=5)
# tf2_ros' static broadcaster: a subscriber that joins later still gets the latest /tf_static message.
STATIC_TF_PROFILE = RosQos(transient_local=True, depth=1)


def mangle(name: str) -> str:
    return name.replace("/", "%")


def fully_qualified(namespace: str, name: str) -> str:
    """A topic's fully qualified name: an absolute ``name`` stays; a relative one goes under ``namespace``."""
    if name.startswith("/"):
        return name
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{name}"


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseArray`` -> ``geometry_msgs::msg::dds_::PoseArray_`` (the type support's name)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, fq_name: str, msgtype: str, type_hash: str) -> str:
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


def topic_key_any_hash(domain_id: int, fq_name: str, msgtype: str) -> str:
    """Every publisher of a topic, whatever type hash (ROS distro) it speaks."""
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type_name(msgtype)}/*"


@dataclass(frozen=True)
class NodeId:
    """Who the bridge is in the ROS graph."""

    domain_id: int
    zid: str  # the zenoh session id, as zenoh prints it
    node_id: int
    namespace: str  # "/" or "/harvester1"
    name: str
    enclave: str = "/"

    def _head(self, entity_id: int, kind: str) -> str:
        ns = self.namespace if self.namespace.startswith("/") else "/" + self.namespace
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(ns.rstrip('/') or '/')}/{mangle(self.name)}"
        )

    def node_token(self) -> str:
        return self._head(self.node_id, NODE)

    def endpoint_token(
        self, entity_id: int, kind: str, fq_name: str, msgtype: str, type_hash: str, qos: str = DEFAULT_QOS
    ) -> str:
        return (
            f"{self._head(entity_id, kind)}/{mangle(fq_name)}/{mangle(dds_type_name(msgtype))}/"
            f"{mangle(type_hash)}/{qos}"
        )


def gid(liveliness_key: str) -> bytes:
    """The entity's GID as rmw_zenoh derives it from its liveliness key."""
    import xxhash

    return xxhash.xxh3_128_intdigest(liveliness_key.encode()).to_bytes(GID_SIZE, "little")


def encode_attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    from zenoh import ext

    if len(source_gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(source_gid)}")
    return ext.z_serialize(
        (ext.Int64(sequence_number), ext.Int64(source_timestamp_ns), bytes(source_gid))
    ).to_bytes()


def decode_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID); raises ValueError on a malformed attachment."""
    import zenoh
    from zenoh import ext

    try:
        seq, stamp, source_gid = ext.z_deserialize(tuple[ext.Int64, ext.Int64, bytes], zenoh.ZBytes(data))
    except Exception as exc:  # zenoh raises its own error type for short or malformed input
        raise ValueError(f"not an rmw_zenoh attachment: {exc}") from None
    if len(source_gid) != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment: a {len(source_gid)}-byte GID")
    return int(seq), int(stamp), bytes(source_gid)
