"""A ROS 2 camera as Pomona's source: ``sensor_msgs/Image`` colour + aligned depth and ``CameraInfo`` (what
the RealSense ROS driver publishes), paired by stamp; over rmw_zenoh keys on the same Zenoh
(``transport = "zenoh"``) or through rclpy and the installed RMW, DDS (``transport = "rclpy"``).

zenoh: subscribes to each topic under any type hash (``<domain>/<topic>/<type>/*``, so a Humble
publisher's ``TypeHashNotSupported`` matches too). rclpy: a node of its own that takes the serialised
messages (reliable by default, as realsense2_camera publishes; a publisher whose QoS cannot match is
counted as ``incompatible_qos``). Either way the CDR is decoded with ``rosbags``. Colour ``rgb8`` or
``bgr8``, or a ``sensor_msgs/CompressedImage`` (jpeg or png, image_transport's
``.../image_raw/compressed``) with ``color_compressed``; depth ``16UC1`` (millimetres) or ``32FC1``
(metres, stored as millimetres). A colour and a depth image
whose stamps lie within ``pair_tolerance_s`` make a frame; ``read()`` hands on the newest pair (older
unread pairs are superseded, as a busy camera loop would drop them). A message that cannot be used
(unknown encoding, a size that does not add up, a lens model Pomona cannot undistort) is counted by
reason and said once on the next ``read()`` as a missed frame, which the camera counts as
``camera_missed``. The capture stamp is the images' header stamp, unless it lies further than
``max_stamp_age_s`` from the host clock (a ROS clock that is not the host's): then the arrival time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Ros2SourceConfig:
    domain_id: int = 0
    ros_distro: str = "jazzy"  # rosbags' message definitions to decode with
    # The RealSense ROS driver's names (camera namespace "camera", align_depth enabled).
    color_topic: str = "/camera/camera/color/image_raw"
    depth_topic: str = "/camera/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: str = "/camera/camera/color/camera_info"
    pair_tolerance_s: float = 0.01  # colour and depth stamps this close are one capture
    timeout_s: float = 2.0  # read() waits this long for a pair, then the frame counts as missed
    max_stamp_age_s: float = 1.0  # a header stamp further than this from the host clock is not trusted
    # "zenoh": rmw_zenoh keys on Pomona's router; "rclpy": a ROS 2 node through the installed RMW (DDS).
    transport: str = "zenoh"
    # colour_topic carries sensor_msgs/CompressedImage (jpeg or png), e.g. ".../color/image_raw/compressed".
    color_compressed: bool = False
    # rclpy: a reliable subscription, as realsense2_camera publishes (its default QoS); a best-effort
    # camera needs false (said as incompatible_qos). Best effort loses most 640x480 images on the way.
    reliable: bool = True
    # The camera's declared resolution: an image or CameraInfo larger than this is refused before it is
    # decoded (a compressed image by its header), never the codec's 8192x8192 for everyone.
    max_width: int = 640
    max_height: int = 480
    # rclpy: whose messages are taken: the fully qualified node names of the camera's publishers
    # (realsense2_camera's default "/camera/camera") and/or publisher GIDs (hex); both empty: any
    # publisher (said at start). Anything else is counted as foreign_publisher.
    publisher_nodes: list[str] = field(default_factory=lambda: ["/camera/camera"])
    publisher_gids: list[str] = field(default_factory=list)
    # ROS_AUTOMATIC_DISCOVERY_RANGE of the source's node (rclpy): LOCALHOST unless the cell says SUBNET.
    discovery_range: str = "LOCALHOST"
    # CameraInfo is fixed by the first one taken; a different one is counted as camera_info_changed
    # unless the operator allows changes (a camera re-calibrated while running).
    allow_camera_info_change: bool = False
    # Colour and depth pair only when their header frame ids agree (aligned depth carries the colour's
    # optical frame); non-empty: both must be this one.
    frame_id: str = ""


log = logging.getLogger("camera_ingest")

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
KEEP = 4  # unpaired images kept per stream, undecoded (the message's own buffer, no copy)
MAX_DISTORTION = 14  # OpenCV's longest coefficient vector (the Frame's own bound)
# Every reason the source counts a message by (pomona_bad_messages_total{reason} of the camera).
REASONS = (
    "bad_cdr",
    "color_encoding",
    "color_size",
    "color_format",
    "color_decode",
    "depth_encoding",
    "depth_size",
    "camera_info",
    "lens_model",
    "camera_info_changed",
    "foreign_publisher",
    "frame_id_mismatch",
    "incompatible_qos",
    "unusable",  # anything else a message made the source raise (a bug's net: counted, said, not fatal)
)


class UnusableMessageError(ValueError):
    """A message the source cannot use; ``reason`` is the low-cardinality count key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _check_size(reason: str, what: str, w: int, h: int, limit: tuple[int, int] | None) -> None:
    if limit is not None and (w > limit[0] or h > limit[1]):
        raise UnusableMessageError(
            reason, f"{what} {w}x{h} is larger than the camera's {limit[0]}x{limit[1]}"
        )


def check_color(img, limit: tuple[int, int] | None = None) -> None:
    """UnusableMessageError unless ``img`` is an rgb8/bgr8 Image of at most ``limit`` (width, height)."""
    if img.encoding not in ("rgb8", "bgr8"):
        raise UnusableMessageError("color_encoding", f"colour encoding {img.encoding!r} (rgb8 or bgr8)")
    h, w, step = int(img.height), int(img.width), int(img.step)
    if h <= 0 or w <= 0 or step < 3 * w or len(img.data) != h * step:
        raise UnusableMessageError(
            "color_size", f"colour image {w}x{h} step {step} with {len(img.data)} bytes"
        )
    _check_size("color_size", "colour image", w, h, limit)


def decode_color(img, limit: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) RGB uint8 of an ``rgb8``/``bgr8`` Image; ValueError naming what is wrong."""
    check_color(img, limit)
    h, w, step = int(img.height), int(img.width), int(img.step)
    a = np.asarray(img.data, np.uint8).reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    return np.ascontiguousarray(a[:, :, ::-1] if img.encoding == "bgr8" else a)


def check_compressed(img, limit: tuple[int, int] | None = None) -> tuple[int, int]:
    """(height, width) of a jpeg or png CompressedImage read from its header (no decoding): the bytes must
    be what ``format`` says and the size at most ``limit``; UnusableMessageError otherwise."""
    from services.runtime.image_transport import image_header

    fmt = img.format.lower()
    kind = "jpeg" if ("jpeg" in fmt or "jpg" in fmt) else "png" if "png" in fmt else ""
    if not kind:
        raise UnusableMessageError("color_format", f"compressed colour format {img.format!r} (jpeg or png)")
    try:
        found, h, w = image_header(bytes(memoryview(np.asarray(img.data, np.uint8))[:65536]))
    except ValueError as exc:
        raise UnusableMessageError("color_format", f"compressed colour ({img.format}): {exc}") from None
    if found != kind:
        raise UnusableMessageError("color_format", f"compressed colour says {img.format!r} but is {found}")
    if h <= 0 or w <= 0:
        raise UnusableMessageError("color_size", f"compressed colour {w}x{h}")
    _check_size("color_size", "compressed colour", w, h, limit)
    return h, w


def decode_compressed(img, limit: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) RGB uint8 of a jpeg or png CompressedImage (image_transport's ``format`` says which),
    decoded only once its header's format and size passed :func:`check_compressed`."""
    import cv2

    h, w = check_compressed(img, limit)
    bgr = cv2.imdecode(np.asarray(img.data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape != (h, w, 3):
        raise UnusableMessageError("color_decode", f"compressed colour ({img.format}) does not decode")
    return np.ascontiguousarray(bgr[:, :, ::-1])


DEPTH_BPP = {"16UC1": 2, "mono16": 2, "32FC1": 4}


def check_depth(img, limit: tuple[int, int] | None = None) -> None:
    """UnusableMessageError unless ``img`` is a 16UC1/32FC1 Image of at most ``limit`` (width, height)."""
    h, w, step = int(img.height), int(img.width), int(img.step)
    bpp = DEPTH_BPP.get(img.encoding)
    if bpp is None:
        raise UnusableMessageError("depth_encoding", f"depth encoding {img.encoding!r} (16UC1 or 32FC1)")
    if h <= 0 or w <= 0 or step < bpp * w or len(img.data) != h * step:
        raise UnusableMessageError(
            "depth_size", f"depth image {w}x{h} step {step} with {len(img.data)} bytes"
        )
    _check_size("depth_size", "depth image", w, h, limit)


def decode_depth(img, limit: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) uint16 millimetres of a ``16UC1`` or ``32FC1`` Image (0: no reading)."""
    check_depth(img, limit)
    h, w, step = int(img.height), int(img.width), int(img.step)
    bpp = DEPTH_BPP[img.encoding]
    order = ">" if img.is_bigendian else "<"
    rows = np.asarray(img.data, np.uint8).reshape(h, step)[:, : bpp * w]
    if bpp == 2:
        return np.ascontiguousarray(rows).view(f"{order}u2").reshape(h, w).astype(np.uint16)
    metres = np.ascontiguousarray(rows).view(f"{order}f4").reshape(h, w)
    mm = np.where(np.isfinite(metres) & (metres > 0), np.rint(metres * 1000.0), 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def intrinsics_of(info, limit: tuple[int, int] | None = None):
    """Pomona's CameraIntrinsics of a CameraInfo (K, D, distortion_model, size at most ``limit``);
    UnusableMessageError when unusable: whatever it holds, never an error of the Frame's own checks."""
    from proto.v1 import messages as m

    k = np.asarray(info.k, float)
    if k.shape != (9,) or not np.all(np.isfinite(k)) or not (k[0] > 0 and k[4] > 0):
        raise UnusableMessageError("camera_info", f"camera_info K {k.tolist()}"[:200])
    if not (np.all(np.abs(k) < 1e9) and k[2] >= 0 and k[5] >= 0):
        raise UnusableMessageError("camera_info", f"camera_info K {k.tolist()}"[:200])
    d = np.asarray(info.d, float)
    if d.ndim != 1 or d.size > MAX_DISTORTION or not np.all(np.isfinite(d)):
        raise UnusableMessageError(
            "camera_info", f"camera_info D has {d.size} coefficients (at most {MAX_DISTORTION}, finite)"
        )
    w, h = int(info.width), int(info.height)
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise UnusableMessageError("camera_info", f"camera_info size {w}x{h}")
    _check_size("camera_info", "camera_info size", w, h, limit)
    model = info.distortion_model or "plumb_bob"
    if model not in m.DISTORTION_MODELS:
        if np.any(d != 0):
            raise UnusableMessageError(
                "lens_model", f"lens model {model[:40]!r} is not one of {m.DISTORTION_MODELS}"
            )
        model = "plumb_bob"  # no distortion at all: an ideal lens, whatever its name
    try:
        return _intrinsics(m, k, d, w, h, model)
    except ValueError as exc:  # the message's own checks: still this CameraInfo's fault, counted
        raise UnusableMessageError("camera_info", f"camera_info: {exc}"[:200]) from None


def _intrinsics(m, k, d, w, h, model):
    return m.CameraIntrinsics(
        fx=float(k[0]),
        fy=float(k[4]),
        cx=float(k[2]),
        cy=float(k[5]),
        width=w,
        height=h,
        distortion=d if d.size else np.zeros(5),
        distortion_model=model,
    )


def _same(a, b) -> bool:
    """Whether two CameraIntrinsics describe the same camera (K, D, model, size)."""
    return (a.fx, a.fy, a.cx, a.cy, a.width, a.height, a.distortion_model) == (
        b.fx,
        b.fy,
        b.cx,
        b.cy,
        b.width,
        b.height,
        b.distortion_model,
    ) and np.array_equal(a.distortion, b.distortion)


class Ros2Source:
    """The camera source (``source = "ros2"``). ``bus``: a Pomona bus to subscribe on (tests pass a fake);
    by default a Zenoh session of ``bus_cfg``."""

    def __init__(self, cfg: Ros2SourceConfig, bus_cfg=None, bus=None) -> None:
        from services.camera_ingest.frames import SourceError
        from services.ros2_bridge import keys as rk
        from services.ros2_bridge.convert import RosTypes

        try:
            self.types = RosTypes(cfg.ros_distro)
        except ValueError as exc:
            raise SourceError(f"ros2 source: {exc}") from None
        if cfg.transport not in ("zenoh", "rclpy"):
            raise SourceError(f"ros2 source: transport {cfg.transport!r} is not zenoh or rclpy")
        self.cfg = cfg
        self.limit = (cfg.max_width, cfg.max_height)
        self._own_bus = bus is None and cfg.transport == "zenoh"
        self._listener = None
        if self._own_bus:
            from services.runtime.bus import open_bus

            bus = open_bus(bus_cfg)
        self.bus = bus
        self._cv = threading.Condition()
        # stamp -> (header frame id, the checked but undecoded message): decoded once it has a partner
        self._color: dict[int, tuple[str, object]] = {}
        self._depth: dict[int, tuple[str, object]] = {}
        self._pair: tuple[int, np.ndarray, np.ndarray, int] | None = None  # stamp, colour, depth, arrival
        self._info = None
        self.rejected: Counter[str] = Counter()  # by reason, since the start
        self._unsaid: Counter[str] = Counter()  # not yet reported by read()
        self._uncounted: Counter[str] = Counter()  # not yet taken by the service's metrics
        self.superseded = 0  # pairs replaced by a newer one before read() took them
        self.received: Counter[str] = Counter()  # messages by type (Image counts colour and depth)
        self.unpaired = 0  # images dropped without a partner (older than a pair, or past KEEP)
        self.arrival_stamps = 0
        self.frames = 0
        self.last_rejection = ""
        self._handles = []
        streams = (
            (
                cfg.color_topic,
                *(
                    (COMPRESSED_IMAGE, self._on_compressed)
                    if cfg.color_compressed
                    else (IMAGE, self._on_color)
                ),
            ),
            (cfg.depth_topic, IMAGE, self._on_depth),
            (cfg.camera_info_topic, CAMERA_INFO, self._on_info),
        )
        if cfg.transport == "rclpy":
            from services.ros2_bridge import dds

            try:
                self._listener = dds.RclpyListener(
                    cfg.domain_id, "pomona_camera_ingest", discovery_range=cfg.discovery_range
                )
                allowed = dds.PublisherFilter(self._listener, cfg.publisher_nodes, cfg.publisher_gids)
                if allowed.anyone:
                    log.warning(
                        "ros2 source: no publisher_nodes or publisher_gids: any publisher is the camera"
                    )
                qos = rk.RosQos(reliable=True, depth=5) if cfg.reliable else rk.SENSOR_DATA_PROFILE
                for topic, msgtype, handler in streams:
                    guarded = self._guard(msgtype, handler)

                    def on_bytes(data, gid, t=topic, g=guarded) -> None:
                        if allowed(t, gid):
                            g(t, data)
                        else:
                            self._reject("foreign_publisher", f"{t}: a publisher that is not the camera's")

                    self._listener.subscribe(
                        topic,
                        msgtype,
                        qos,
                        on_bytes,
                        on_incompatible=lambda t=topic: self._reject(
                            "incompatible_qos", f"{t}: the publisher's QoS does not match (ros2.reliable)"
                        ),
                    )
            except dds.Ros2UnavailableError as exc:
                if self._listener is not None:
                    self._listener.close()
                raise SourceError(f"ros2 source: {exc}") from None
            self._listener.start()
            return
        for topic, msgtype, handler in streams:
            key = rk.topic_key_any_hash(cfg.domain_id, topic, msgtype)
            self._handles.append(bus.subscribe(key, self._guard(msgtype, handler)))

    def _guard(self, msgtype: str, handler):
        """The callback of one stream: every failure a message can cause is counted here, never raised
        into the bus's or rclpy's thread (an exception there ends the spin and the camera stalls)."""

        def on_payload(key: str, payload: bytes) -> None:
            try:
                with self._cv:
                    self.received[msgtype.rsplit("/", 1)[-1]] += 1
                try:
                    msg = self.types.deserialize(payload, msgtype)
                except Exception:  # rosbags raises several types on a truncated or foreign payload
                    self._reject("bad_cdr", f"{msgtype} on {key} is not CDR of that type")
                    return
                handler(msg)
            except UnusableMessageError as exc:
                self._reject(exc.reason, str(exc))
            except Exception as exc:
                log.exception("ros2 source: %s on %s", msgtype, key)
                self._reject("unusable", f"{msgtype} on {key}: {type(exc).__name__}: {exc}"[:300])

        return on_payload

    def _reject(self, reason: str, detail: str) -> None:
        with self._cv:
            self.last_rejection = detail
            self.rejected[reason] += 1
            self._unsaid[reason] += 1
            self._uncounted[reason] += 1
            self._cv.notify_all()

    def take_rejected(self) -> Counter[str]:
        """The rejections since the last call (the service counts them in pomona_bad_messages_total)."""
        with self._cv:
            out, self._uncounted = self._uncounted, Counter()
        return out

    def _on_info(self, info) -> None:
        intr = intrinsics_of(info, self.limit)
        with self._cv:
            if (
                self._info is not None
                and not self.cfg.allow_camera_info_change
                and not _same(self._info, intr)
            ):
                raise UnusableMessageError(
                    "camera_info_changed", "a CameraInfo unlike the first (ros2.allow_camera_info_change)"
                )
            self._info = intr

    def _on_color(self, img) -> None:
        check_color(img, self.limit)
        self._add(self._color, self._depth, img, is_color=True)

    def _on_compressed(self, img) -> None:
        check_compressed(img, self.limit)
        self._add(self._color, self._depth, img, is_color=True)

    def _on_depth(self, img) -> None:
        check_depth(img, self.limit)
        self._add(self._depth, self._color, img, is_color=False)

    def _decode(self, img, is_color: bool) -> np.ndarray:
        if not is_color:
            return decode_depth(img, self.limit)
        if self.cfg.color_compressed:
            return decode_compressed(img, self.limit)
        return decode_color(img, self.limit)

    def _add(self, mine: dict, other: dict, img, is_color: bool) -> None:
        tol = int(self.cfg.pair_tolerance_s * 1e9)
        stamp, frame = stamp_ns(img.header), str(img.header.frame_id)
        if self.cfg.frame_id and frame != self.cfg.frame_id:
            raise UnusableMessageError(
                "frame_id_mismatch", f"an image in frame {frame[:64]!r}, not {self.cfg.frame_id!r}"
            )
        with self._cv:
            near = [s for s in other if abs(s - stamp) <= tol and other[s][0] == frame]
            if not near:
                mine[stamp] = (frame, img)
                while len(mine) > KEEP:
                    del mine[min(mine)]
                    self.unpaired += 1
                return
            match = min(near, key=lambda s: abs(s - stamp))
            partner = other.pop(match)[1]
            for s in [s for s in other if s < match]:  # older than the pair: never paired now
                del other[s]
                self.unpaired += 1
        # Decoded outside the lock, only now that the two make a frame.
        color_msg, depth_msg = (img, partner) if is_color else (partner, img)
        color, depth = self._decode(color_msg, True), self._decode(depth_msg, False)
        with self._cv:
            if self._pair is not None:
                self.superseded += 1
            self._pair = (stamp if is_color else match, color, depth, time.time_ns())
            self._cv.notify_all()

    def read(self):
        from services.camera_ingest.frames import MissedFrameError, RawFrame

        deadline = time.monotonic() + self.cfg.timeout_s
        with self._cv:
            while self._pair is None or self._info is None:
                if self._unsaid:
                    said = ", ".join(f"{n} {r}" for r, n in self._unsaid.items())
                    self._unsaid.clear()
                    raise MissedFrameError(f"ros2: unusable messages: {said} (last: {self.last_rejection})")
                left = deadline - time.monotonic()
                if left <= 0:
                    what = "no CameraInfo" if self._info is None else "no colour+depth pair"
                    raise MissedFrameError(f"ros2: {what} within {self.cfg.timeout_s} s")
                self._cv.wait(left)
            stamp, color, depth, arrival = self._pair
            self._pair = None
            intr = self._info
        if color.shape[:2] != depth.shape or (intr.width, intr.height) != (color.shape[1], color.shape[0]):
            raise MissedFrameError(
                f"ros2: colour {color.shape[1]}x{color.shape[0]}, depth {depth.shape[1]}x{depth.shape[0]} and "
                f"camera_info {intr.width}x{intr.height} disagree (is the depth aligned to colour?)"
            )
        if abs(arrival - stamp) > self.cfg.max_stamp_age_s * 1e9:
            self.arrival_stamps += 1
            stamp = arrival
        self.frames += 1
        return RawFrame(color, depth, 0.001, intr, stamp)

    def close(self) -> None:
        for h in self._handles:
            h.close()
        self._handles.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._own_bus:
            self.bus.close()
        log.info(
            "ros2 source: %d frames, %d pairs superseded, %d images unpaired, rejected %s, %d arrival-stamped; "
            "received %s",
            self.frames,
            self.superseded,
            self.unpaired,
            dict(self.rejected) or "none",
            self.arrival_stamps,
            dict(self.received),
        )
