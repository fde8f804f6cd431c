"""Copy a recording as a ROS 2 bag: rosbag2 (MCAP storage, ``ros2msg`` schemas, CDR) of what the ROS 2 bridge publishes.

``pomona export-ros2 S.mcap --out BAG`` writes the folder ``BAG`` (``metadata.yaml`` and ``BAG_0.mcap``)
with rosbags' rosbag2 writer: ``ros2 bag play BAG``, RViz through it, rosbags' readers and the MCAP
libraries' ROS 2 support (``mcap-ros2-support``) all read it. The topics, frames and messages are the
bridge's (``services.ros2_bridge.convert.Translator``, docs/ros2.md): PoseArray of the valid grasps,
MarkerArray of the tracked fruits, tf base -> camera, and with ``--images`` colour, aligned depth and
CameraInfo. Bag time is each message's recording time. A message that does not decode is counted and
left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="a pomona record file (.mcap)")
    p.add_argument("--out", type=Path, required=True, help="the rosbag2 folder to write (must not exist)")
    p.add_argument("--images", action="store_true", help="also colour, aligned depth and CameraInfo (big)")
    p.add_argument("--camera", default="", help="only this camera's messages (default: every camera)")
    p.add_argument(
        "--ros-distro", default="jazzy", help="message definitions and type hashes (default jazzy)"
    )
    p.add_argument("--namespace", default="", help="ROS namespace of the relative topic names (default /)")
    p.add_argument("--base-frame", default="base_link", help="frame id of the base (default base_link)")
    p.add_argument(
        "--camera-frame",
        default="camera_color_optical_frame",
        help="frame id of the camera (default camera_color_optical_frame)",
    )


class Ros2BagWriter:
    """A rosbag2 folder of what the bridge would publish, written as Pomona messages come in: ``pomona
    export-ros2`` feeds it a recording, ``pomona record --ros2 BAG`` the live bus. ``feed`` takes a
    Pomona key and its msgpack payload; one Translator per camera; bag time is ``log_ns``."""

    def __init__(
        self,
        out: Path,
        images: bool = False,
        camera: str = "",
        ros_distro: str = "jazzy",
        namespace: str = "",
        base_frame: str = "base_link",
        camera_frame: str = "camera_color_optical_frame",
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        from services.ros2_bridge import convert
        from services.ros2_bridge.config import Ros2TopicsConfig
        from services.ros2_bridge.keys import fully_qualified

        if out.exists():
            raise FileExistsError(f"{out}: exists (a rosbag2 folder is written new)")
        self.out = out
        self.camera = camera
        self.images = images
        self.types = convert.RosTypes(ros_distro)
        self.conv = convert.Converter(self.types, base_frame=base_frame, camera_frame=camera_frame)
        self.translators: dict[str, convert.Translator] = {}
        probe = convert.Translator(self.conv, True, images)
        self.wanted = set(probe.inputs())
        names = Ros2TopicsConfig()
        self.written: dict[str, int] = {}
        self.skipped: dict[str, int] = {}
        self.undecodable = 0
        self.bag = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        self.bag.open()
        self.conns = {}
        for what in probe.outputs():
            msgtype, attr = convert.OUTPUTS[what]
            topic = fully_qualified(namespace, getattr(names, attr))
            self.conns[what] = (
                topic,
                self.bag.add_connection(topic, msgtype, typestore=self.types.store),
                msgtype,
            )

    def feed(self, key: str, payload: bytes, log_ns: int) -> None:
        from proto import codec
        from proto.codec import DecodeError
        from proto.v1 import keys
        from services.ros2_bridge import convert
        from services.runtime.image_transport import decompress

        topic = keys.topic_for_key(key)
        if topic is None or topic.name not in self.wanted:
            return
        cam = key.split("/")[2]
        if self.camera and cam != self.camera:
            return
        try:
            msg = codec.decode(payload, topic.message)
            if topic is keys.FRAME:
                msg = decompress(msg)  # recorded as it crossed a link: compressed
        except DecodeError:
            self.undecodable += 1
            return
        tr = self.translators.setdefault(cam, convert.Translator(self.conv, True, self.images))
        sends, skips = tr.feed(topic.name, msg)
        for reason, n in skips.items():
            self.skipped[reason] = self.skipped.get(reason, 0) + n
        for what, ros_msg in sends:
            name, conn, msgtype = self.conns[what]
            self.bag.write(conn, log_ns, self.types.serialize(ros_msg, msgtype))
            self.written[name] = self.written.get(name, 0) + 1

    def close(self) -> None:
        self.bag.close()  # metadata.yaml: a bag is complete only once closed

    def counts(self) -> dict:
        return {"written": self.written, "skipped": self.skipped, "undecodable": self.undecodable}


def export(
    recording: Path,
    out: Path,
    images: bool = False,
    camera: str = "",
    ros_distro: str = "jazzy",
    namespace: str = "",
    base_frame: str = "base_link",
    camera_frame: str = "camera_color_optical_frame",
) -> dict:
    """Write the bag; returns counts: messages written per ROS topic, skipped by reason, undecodable."""
    from services.recorder.mcap_io import read_messages

    try:
        bag = Ros2BagWriter(out, images, camera, ros_distro, namespace, base_frame, camera_frame)
    except FileExistsError:
        raise SystemExit(f"--out {out}: exists (a rosbag2 folder is written new)") from None
    try:
        for rec in read_messages(recording):
            bag.feed(rec.key, rec.payload, rec.log_ns)
    finally:
        bag.close()
    return bag.counts()


def run(args: argparse.Namespace) -> int:
    import sys

    from services.recorder.mcap_io import RecordingDamagedError, RecordingError, check_file

    try:
        check_file(args.recording)
        counts = export(
            args.recording,
            args.out,
            args.images,
            args.camera,
            args.ros_distro,
            args.namespace,
            args.base_frame,
            args.camera_frame,
        )
    except RecordingDamagedError as exc:
        print(f"pomona export-ros2: {exc} ({args.out} holds what came before)", file=sys.stderr)
        return 1
    except RecordingError as exc:
        print(f"pomona export-ros2: {exc}", file=sys.stderr)
        return 2
    for topic, n in sorted(counts["written"].items()):
        print(f"{topic}: {n}")
    if counts["skipped"]:
        print("left out: " + ", ".join(f"{k} {v}" for k, v in sorted(counts["skipped"].items())))
    if counts["undecodable"]:
        print(f"undecodable messages: {counts['undecodable']}")
    print(f"wrote {args.out}")
    return 0
