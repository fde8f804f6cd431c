"""The bridge's pure core: Pomona messages in, ROS 2 messages (``rosbags`` objects) and CDR bytes out.

No bus here. Types, CDR and RIHS01 type hashes all come from ``rosbags``' type store of one ROS 2
distribution (``RosTypes``), so what is serialised and the hash in its key expression always agree.
Frames: Pomona's camera frame is the optical frame (x right, y down, z forward), the ROS convention for
``*_optical_frame``; the base frame is the robot's (x forward, y left, z up, REP 103).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from proto.v1 import messages as m

POSE_ARRAY = "geometry_msgs/msg/PoseArray"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
# Distributions before type hashes (REP 2011): rmw_zenoh writes this in place of a hash.
NO_TYPE_HASH = "TypeHashNotSupported"
_DISTROS_WITHOUT_HASH = ("foxy", "galactic", "humble")

FRUIT_NS, LABEL_NS = "pomona_fruits", "pomona_fruit_ids"
FRUIT_RGBA = (0.85, 0.1, 0.1, 0.6)
LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)
LABEL_HEIGHT_M = 0.03

_NUMPY = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "uint8": np.uint8,
    "int8": np.int8,
    "uint16": np.uint16,
    "int16": np.int16,
    "uint32": np.uint32,
    "int32": np.int32,
    "uint64": np.uint64,
    "int64": np.int64,
    "float32": np.float32,
    "float64": np.float64,
}


class RosTypes:
    """One distribution's message types: construction with defaults, CDR, RIHS01 hashes."""

    def __init__(self, distro: str = "jazzy") -> None:
        from rosbags.typesys import Stores, get_typestore

        try:
            store = Stores(f"ros2_{distro}")
        except ValueError:
            known = sorted(s.value.removeprefix("ros2_") for s in Stores if s.value.startswith("ros2_"))
            raise ValueError(f"ros_distro {distro!r} is not one rosbags knows: {known}") from None
        self.distro = distro
        self.store = get_typestore(store)

    def type_hash(self, msgtype: str) -> str:
        if self.distro in _DISTROS_WITHOUT_HASH:
            return NO_TYPE_HASH
        return self.store.hash_rihs01(msgtype)

    def serialize(self, msg, msgtype: str) -> bytes:
        return bytes(self.store.serialize_cdr(msg, msgtype))

    def deserialize(self, data: bytes, msgtype: str):
        return self.store.deserialize_cdr(data, msgtype)

    def new(self, msgtype: str, **fields):
        """A message with every field not given at its default (zero, empty)."""
        _, defs = self.store.fielddefs[msgtype]
        values = {}
        for name, desc in defs:
            values[name] = fields.pop(name) if name in fields else self._default(desc)
        if fields:
            raise TypeError(f"{msgtype} has no field(s) {sorted(fields)}")
        return self.store.types[msgtype](**values)

    def _default(self, desc):
        from rosbags.typesys.base import Nodetype

        kind, arg = desc
        if kind == Nodetype.BASE:
            base = arg[0]
            if base == "string" or base == "wstring":
                return ""
            if base == "bool":
                return False
            return 0.0 if base.startswith("float") else 0
        if kind == Nodetype.NAME:
            return self.new(arg)
        sub, n = arg
        if sub[0] == Nodetype.BASE and sub[1][0] in _NUMPY:
            return np.zeros(n if kind == Nodetype.ARRAY else 0, _NUMPY[sub[1][0]])
        return [self._default(sub) for _ in range(n if kind == Nodetype.ARRAY else 0)]


@dataclass
class Converter:
    """Pomona -> ROS 2 for one bridge configuration."""

    types: RosTypes
    base_frame: str = "base_link"
    camera_frame: str = "camera_color_optical_frame"
    marker_lifetime_s: float = 1.0
    default_radius_m: float = 0.04

    @cached_property
    def _rotation(self):
        from scipy.spatial.transform import Rotation

        return Rotation

    # -- pieces -------------------------------------------------------------------------------
    def header(self, stamp_ns: int, frame_id: str):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        t = self.types.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
        return self.types.new("std_msgs/msg/Header", stamp=t, frame_id=frame_id)

    def quaternion(self, R: np.ndarray):
        x, y, z, w = self._rotation.from_matrix(np.asarray(R, float)).as_quat()
        return self.types.new("geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w))

    def pose(self, T: np.ndarray):
        T = np.asarray(T, float)
        p = self.types.new("geometry_msgs/msg/Point", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
        return self.types.new("geometry_msgs/msg/Pose", position=p, orientation=self.quaternion(T[:3, :3]))

    # -- topics -------------------------------------------------------------------------------
    def pose_array(self, grasps: m.GraspPoses) -> tuple[object, dict[str, int]]:
        """The frame's valid grasps as poses in the base frame, in the message's order, and the count of
        those left out by reason (``invalid``, ``no_base_pose``: no camera mounting known)."""
        poses, skipped = [], {}
        for g in grasps.grasps:
            if not g.valid:
                skipped["invalid"] = skipped.get("invalid", 0) + 1
            elif g.T_base_grasp is None:
                skipped["no_base_pose"] = skipped.get("no_base_pose", 0) + 1
            else:
                poses.append(self.pose(g.T_base_grasp))
        msg = self.types.new(
            POSE_ARRAY, header=self.header(grasps.header.stamp_ns, self.base_frame), poses=poses
        )
        return msg, skipped

    def marker_array(self, tracks: m.FruitTracks, grasps: m.GraspPoses | None = None):
        """A DELETEALL (RViz forgets the last frame's fruits), then per tracked fruit a sphere at its
        filtered centre (base frame) sized by its grasp's sphere, and a text label: marker id = track id."""
        radius = {}
        if grasps is not None:
            radius = {g.detection_index: float(g.radius_m) for g in grasps.grasps if g.radius_m > 0}
        hdr = self.header(tracks.header.stamp_ns, self.base_frame)
        life_s, life_ns = divmod(round(self.marker_lifetime_s * 1e9), 1_000_000_000)
        lifetime = self.types.new("builtin_interfaces/msg/Duration", sec=life_s, nanosec=life_ns)
        Marker = self.types.store.types["visualization_msgs/msg/Marker"]
        markers = [
            self.types.new("visualization_msgs/msg/Marker", header=hdr, ns=FRUIT_NS, action=Marker.DELETEALL)
        ]
        for f in tracks.fruits:
            r = radius.get(f.detection_index, self.default_radius_m)
            T = np.eye(4)
            T[:3, 3] = f.position_m
            d = 2.0 * r
            markers.append(
                self.types.new(
                    "visualization_msgs/msg/Marker",
                    header=hdr,
                    ns=FRUIT_NS,
                    id=int(f.fruit_id),
                    type=Marker.SPHERE,
                    action=Marker.ADD,
                    pose=self.pose(T),
                    scale=self.types.new("geometry_msgs/msg/Vector3", x=d, y=d, z=d),
                    color=self._rgba(FRUIT_RGBA),
                    lifetime=lifetime,
                )
            )
            T[2, 3] += r + LABEL_HEIGHT_M  # above the sphere (base z is up)
            markers.append(
                self.types.new(
                    "visualization_msgs/msg/Marker",
                    header=hdr,
                    ns=LABEL_NS,
                    id=int(f.fruit_id),
                    type=Marker.TEXT_VIEW_FACING,
                    action=Marker.ADD,
                    pose=self.pose(T),
                    scale=self.types.new("geometry_msgs/msg/Vector3", z=LABEL_HEIGHT_M),
                    color=self._rgba(LABEL_RGBA),
                    lifetime=lifetime,
                    text=str(int(f.fruit_id)),
                )
            )
        return self.types.new(MARKER_ARRAY, markers=markers)

    def _rgba(self, rgba):
        r, g, b, a = rgba
        return self.types.new("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)

    def tf(self, T_base_camera: np.ndarray, stamp_ns: int):
        T = np.asarray(T_base_camera, float)
        tr = self.types.new("geometry_msgs/msg/Vector3", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
        transform = self.types.new(
            "geometry_msgs/msg/Transform", translation=tr, rotation=self.quaternion(T[:3, :3])
        )
        ts = self.types.new(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(stamp_ns, self.base_frame),
            child_frame_id=self.camera_frame,
            transform=transform,
        )
        return self.types.new(TF_MESSAGE, transforms=[ts])

    def images(self, frame: m.Frame) -> tuple[object, object, object | None]:
        """(colour ``rgb8``, aligned depth, CameraInfo or None without intrinsics). Depth is ``16UC1`` in
        millimetres, as the RealSense driver publishes it; another depth scale is re-scaled to that."""
        hdr = self.header(frame.header.stamp_ns, self.camera_frame)
        color = np.ascontiguousarray(frame.color, np.uint8)
        h, w = color.shape[:2]
        color_msg = self.types.new(
            IMAGE, header=hdr, height=h, width=w, encoding="rgb8", step=3 * w, data=color.reshape(-1)
        )
        depth = np.asarray(frame.depth)
        if abs(frame.depth_scale_m - 0.001) > 1e-12:
            depth = np.clip(np.rint(depth * (frame.depth_scale_m / 0.001)), 0, 65535)
        depth = np.ascontiguousarray(depth, "<u2")
        dh, dw = depth.shape
        depth_msg = self.types.new(
            IMAGE,
            header=hdr,
            height=dh,
            width=dw,
            encoding="16UC1",
            step=2 * dw,
            data=depth.view(np.uint8).reshape(-1),
        )
        k = frame.intrinsics
        if k is None:
            return color_msg, depth_msg, None
        K = np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], float)
        P = np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0], float)
        info = self.types.new(
            CAMERA_INFO,
            header=hdr,
            height=k.height,
            width=k.width,
            distortion_model=k.distortion_model,
            d=np.asarray(k.distortion, float),
            k=K,
            r=np.eye(3).reshape(-1),
            p=P,
        )
        return color_msg, depth_msg, info


def T_from_pose(pose) -> np.ndarray:
    """The 4x4 transform of a decoded geometry_msgs Pose (tests, the camera source)."""
    from scipy.spatial.transform import Rotation

    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


# What the bridge sends, by the name its publishers go by: (ROS type, config topic attribute).
OUTPUTS = {
    "grasps": (POSE_ARRAY, "grasps"),
    "fruits": (MARKER_ARRAY, "fruits"),
    "tf": (TF_MESSAGE, "tf"),
    "tf_static": (TF_MESSAGE, "tf_static"),
    "color": (IMAGE, "color_image"),
    "depth": (IMAGE, "depth_image"),
    "camera_info": (CAMERA_INFO, "camera_info"),
}
KEEP_GRASPS = 32  # frames whose grasps wait for their FruitTracks (the fruit spheres' radii)


class Translator:
    """Pomona messages in arrival order -> the ROS messages to send, by output name, and what was left out
    by reason. One per camera; the live bridge and ``pomona export-ros2`` both run it."""

    def __init__(
        self, conv: Converter, publish_tf: bool = True, publish_images: bool = False, static_tf: bool = False
    ) -> None:
        self.conv = conv
        self.publish_tf = publish_tf
        self.publish_images = publish_images
        # The camera mounting as a static transform: sent when it first arrives and when it changes.
        self.static_tf = static_tf
        self._static_T: np.ndarray | None = None
        self._grasps: dict[tuple[int, int], m.GraspPoses] = {}

    def outputs(self) -> list[str]:
        tf = "tf_static" if self.static_tf else "tf"
        out = ["grasps", "fruits"] + ([tf] if self.publish_tf else [])
        return out + (["color", "depth", "camera_info"] if self.publish_images else [])

    def inputs(self) -> list[str]:
        """Pomona topic names to listen to: frames carry the camera pose too, so with images tf comes
        from them; else from the clouds (every frame that had detections)."""
        out = ["grasps", "fruit/tracks"]
        if self.publish_images:
            return [*out, "frame"]
        return [*out, "clouds"] if self.publish_tf else out

    def feed(self, topic: str, msg) -> tuple[list[tuple[str, object]], dict[str, int]]:
        sends: list[tuple[str, object]] = []
        skipped: dict[str, int] = {}
        if topic == "grasps":
            pose_array, skipped = self.conv.pose_array(msg)
            sends.append(("grasps", pose_array))
            self._grasps[(msg.header.epoch, msg.header.frame_id)] = msg
            while len(self._grasps) > KEEP_GRASPS:
                self._grasps.pop(next(iter(self._grasps)))
        elif topic == "fruit/tracks":
            grasps = self._grasps.get((msg.header.epoch, msg.header.frame_id))
            if grasps is None and msg.fruits:
                skipped["fruit_radius_unknown"] = len(msg.fruits)  # drawn at the default radius
            sends.append(("fruits", self.conv.marker_array(msg, grasps)))
        elif topic == "clouds" and self.publish_tf and not self.publish_images:
            self._tf(msg.T_base_camera, msg.header, sends, skipped)
        elif topic == "frame" and self.publish_images:
            color, depth, info = self.conv.images(msg)
            sends += [("color", color), ("depth", depth)]
            if info is None:
                skipped["no_intrinsics"] = 1
            else:
                sends.append(("camera_info", info))
            if self.publish_tf:
                self._tf(msg.T_base_camera, msg.header, sends, skipped)
        return sends, skipped

    def _tf(self, T_base_camera, header: m.Header, sends: list, skipped: dict) -> None:
        if T_base_camera is None:
            skipped["no_camera_pose"] = 1
        elif not self.static_tf:
            sends.append(("tf", self.conv.tf(T_base_camera, header.stamp_ns)))
        elif self._static_T is None or not np.array_equal(self._static_T, T_base_camera):
            self._static_T = np.array(T_base_camera, float)
            sends.append(("tf_static", self.conv.tf(T_base_camera, header.stamp_ns)))
