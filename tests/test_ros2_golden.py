"""Golden bytes for the ROS 2 bridge from the real stack, not from its own modules.

- CDR: every message type the bridge sends, serialised by the bridge (``rosbags``) and by rclpy's own
  ``serialize_message`` (Fast CDR, the type support of the installed ROS 2 Kilted packages), byte for
  byte. Fast CDR leaves alignment padding uninitialised, so those positions (computed here from the
  message definition, CDR's alignment rule) are masked; the bridge writes them as zeros.
- RIHS01 type hashes: the bridge's (in its rmw_zenoh keys and tokens) against the installed packages'
  type descriptions (``share/<pkg>/msg/<Name>.json``, written by rosidl_generator_type_description).
- The attachment: as zenoh-cpp's serialiser writes rmw_zenoh's (int64, int64, then the 16-byte GID as a
  sequence: its length as a LEB128 varint, then the bytes), spelled out here by hand.

Skipped in one line without ROS 2's wheels (``pip install 'pomona[ros2]'``).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from proto.v1 import messages as m
from services.ros2_bridge import convert
from services.ros2_bridge import keys as rk
from services.runtime.ros2_env import rclpy_missing
from tests.proto_samples import samples

needs_rclpy = pytest.mark.skipif(rclpy_missing() is not None, reason=str(rclpy_missing()))

SIZES = {
    "bool": 1,
    "byte": 1,
    "char": 1,
    "octet": 1,
    "int8": 1,
    "uint8": 1,
    "int16": 2,
    "uint16": 2,
    "int32": 4,
    "uint32": 4,
    "float32": 4,
    "int64": 8,
    "uint64": 8,
    "float64": 8,
}


def padding(store, msgtype: str, msg) -> tuple[set[int], int]:
    """(positions of alignment padding in the whole buffer, its length) of ``msg``'s CDR, walked from
    its definition: a primitive of n bytes starts at a multiple of min(n, 8) counted after the 4-byte
    encapsulation header; a string or sequence is a uint32 length, then its elements."""
    from rosbags.typesys.base import Nodetype

    pad: set[int] = set()

    def align(pos: int, n: int) -> int:
        while pos % n:
            pad.add(pos + 4)
            pos += 1
        return pos

    def field(kind, arg, val, pos: int) -> int:
        if kind == Nodetype.BASE:
            t = arg[0]
            if t in ("string", "wstring"):
                return align(pos, 4) + 4 + len(val.encode()) + 1
            return align(pos, min(SIZES[t], 8)) + SIZES[t]
        if kind == Nodetype.NAME:
            return struct_(arg, val, pos)
        (sub_kind, sub_arg), _ = arg
        if kind == Nodetype.SEQUENCE:
            pos = align(pos, 4) + 4
        if sub_kind == Nodetype.BASE and sub_arg[0] in SIZES:
            n = SIZES[sub_arg[0]]
            return (align(pos, min(n, 8)) if len(val) else pos) + n * len(val)
        for v in val:
            pos = field(sub_kind, sub_arg, v, pos)
        return pos

    def struct_(t: str, v, pos: int) -> int:
        for name, (kind, arg) in store.fielddefs[t][1]:
            pos = field(kind, arg, getattr(v, name), pos)
        return pos

    return pad, struct_(msgtype, msg, 0) + 4


def rclpy_message(store, msgtype: str, msg):
    """The same content as rclpy's own message object (field by field from the definition)."""
    from rosbags.typesys.base import Nodetype

    pkg, kind, name = msgtype.split("/")
    out = getattr(importlib.import_module(f"{pkg}.{kind}"), name)()
    for fname, (fkind, arg) in store.fielddefs[msgtype][1]:
        val = getattr(msg, fname)
        if fkind == Nodetype.NAME:
            val = rclpy_message(store, arg, val)
        elif fkind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (sub_kind, sub_arg), _ = arg
            if sub_kind == Nodetype.NAME:
                val = [rclpy_message(store, sub_arg, v) for v in val]
            elif sub_arg[0] in ("uint8", "byte", "octet", "char"):
                val = bytes(np.asarray(val, np.uint8)) if sub_arg[0] != "char" else list(val)
            else:
                val = [x.item() if hasattr(x, "item") else x for x in val]
        elif hasattr(val, "item"):
            val = val.item()
        setattr(out, fname, val)
    return out


TYPES = convert.RosTypes("jazzy")
CONV = convert.Converter(TYPES)


def bridge_messages() -> dict[str, list]:
    """What the bridge sends for the fixture messages, by ROS type."""
    s = samples()
    g0 = s["GraspPoses"].grasps[0]
    grasps = []
    for i in range(3):
        T = np.eye(4)
        a = 0.3 * i + 0.1
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[:3, 3] = [0.5, -0.1 * i, 1.2]
        grasps.append(dataclasses.replace(g0, detection_index=i, T_base_grasp=T, valid=True, radius_m=0.04))
    gp = dataclasses.replace(s["GraspPoses"], grasps=grasps)
    pose_array, _ = CONV.pose_array(gp)
    markers = CONV.marker_array(s["FruitTracks"], gp)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 1.0]
    tf = CONV.tf(T, 1_700_000_000_123_456_789)
    color = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)
    depth = np.arange(6 * 8, dtype=np.uint16).reshape(6, 8) * 7
    intr = m.CameraIntrinsics(fx=500.0, fy=501.0, cx=4.0, cy=3.0, width=8, height=6)
    header = m.make_header(m.Frame.SCHEMA, "harvester1", "cam0", 3, time.time_ns())
    c, d, info = CONV.images(m.Frame(header=header, color=color, depth=depth, intrinsics=intr))
    string = TYPES.new("std_msgs/msg/String", data="hello world")
    return {
        convert.POSE_ARRAY: [pose_array],
        convert.MARKER_ARRAY: [markers],
        convert.TF_MESSAGE: [tf],
        convert.IMAGE: [c, d],
        convert.CAMERA_INFO: [info],
        "std_msgs/msg/String": [string],
    }


def installed(msgtype: str) -> bool:
    return importlib.util.find_spec(msgtype.split("/")[0]) is not None


@needs_rclpy
@pytest.mark.parametrize("msgtype", list(bridge_messages()))
def test_the_bridges_cdr_is_rclpys_byte_for_byte(msgtype):
    if not installed(msgtype):
        pytest.skip(f"{msgtype.split('/')[0]} is not installed (deploy/ros2/build_tf2_msgs.sh)")
    from rclpy.serialization import deserialize_message, serialize_message

    for msg in bridge_messages()[msgtype]:
        ours = TYPES.serialize(msg, msgtype)
        theirs = serialize_message(rclpy_message(TYPES.store, msgtype, msg))
        pad, length = padding(TYPES.store, msgtype, msg)
        assert len(theirs) == length, "rclpy's CDR is not the length the definition walks to"

        def masked(b: bytes, pad=pad, length=length) -> bytes:
            return bytes(0 if i in pad else x for i, x in enumerate(b[:length]))

        assert masked(ours) == masked(theirs), f"{msgtype}: bytes differ outside the padding"
        assert set(ours[length:]) <= {0} and len(ours) - length < 8  # rosbags pads the end with zeros
        assert all(ours[i] == 0 for i in pad)
        # and rclpy reads ours back to the same message
        back = deserialize_message(ours, type(rclpy_message(TYPES.store, msgtype, msg)))
        assert masked(serialize_message(back)) == masked(ours)


@pytest.fixture(autouse=True)
def ament_prefix(monkeypatch):
    """ament_index_python finds packages only through AMENT_PREFIX_PATH (ros2_env.rclpy_env sets it)."""
    from services.runtime.ros2_env import rclpy_env

    monkeypatch.setenv("AMENT_PREFIX_PATH", rclpy_env({}, 0)["AMENT_PREFIX_PATH"])


def description_hash(msgtype: str) -> str:
    from ament_index_python.packages import get_package_share_directory

    pkg, kind, name = msgtype.split("/")
    desc = json.loads((Path(get_package_share_directory(pkg)) / kind / f"{name}.json").read_text())
    (h,) = [t["hash_string"] for t in desc["type_hashes"] if t["type_name"] == msgtype]
    return h


@needs_rclpy
@pytest.mark.parametrize("distro", ["jazzy", "kilted"])
@pytest.mark.parametrize(
    "msgtype",
    [*bridge_messages(), "sensor_msgs/msg/CompressedImage"],
)
def test_rihs01_hashes_are_the_installed_packages(msgtype, distro):
    if not installed(msgtype):
        pytest.skip(f"{msgtype.split('/')[0]} is not installed (deploy/ros2/build_tf2_msgs.sh)")
    assert convert.RosTypes(distro).type_hash(msgtype) == description_hash(msgtype)


@needs_rclpy
def test_the_published_tf2_msgs_hash_is_the_real_packages():
    """The tf2_msgs built from its .msg (deploy/ros2) hashes as the real package does: rosbags' Jazzy
    store carries the real TFMessage definition."""
    if not installed(convert.TF_MESSAGE):
        pytest.skip("tf2_msgs is not installed (deploy/ros2/build_tf2_msgs.sh)")
    assert description_hash(convert.TF_MESSAGE) == convert.RosTypes("jazzy").type_hash(convert.TF_MESSAGE)


def test_the_attachment_is_what_zenoh_cpps_serialiser_writes():
    gid = bytes(range(0xA0, 0xB0))
    want = struct.pack("<qq", 7, 1_700_000_000_000_000_001) + bytes([len(gid)]) + gid
    assert rk.encode_attachment(7, 1_700_000_000_000_000_001, gid) == want
    assert rk.decode_attachment(want) == (7, 1_700_000_000_000_000_001, gid)
