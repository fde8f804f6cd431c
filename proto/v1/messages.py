"""Pomona wire contract, version 1: every message of the pipeline.

Units are SI and named in fields; angles in radians; points in metres in the camera optical frame
(x right, y down, z forward) unless a field's name says otherwise; transforms are ``T_<to>_<from>``.
Colour is RGB. Every message starts with a :class:`Header`.

Evolution rule: add fields only at the END of a message, with a default; never rename, reuse or retype
a field. A breaking change is a new module ``proto/v2`` with new keys.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from proto.codec import array_field

VERSION = 1
MAX_ID = 2**63 - 1  # frame ids, epochs and command ids are signed 64-bit on every reader
# Lens models a CameraIntrinsics may name (cloud processing undistorts each before back-projection):
# OpenCV's (plumb_bob = brown_conrady, rational_polynomial) and RealSense's inverse Brown-Conrady.
DISTORTION_MODELS = (
    "plumb_bob",
    "brown_conrady",
    "rational_polynomial",
    "inverse_brown_conrady",
)


@dataclass(kw_only=True)
class StageStamp:
    """One stage's passage: receive and publish wall-clock times (ns since the Unix epoch)."""

    stage: str
    instance: str
    recv_ns: int
    pub_ns: int


@dataclass(kw_only=True)
class Header:
    """Common header. ``stamp_ns`` is the capture time (not send time); ``frame_id`` is monotonic per camera
    life.

    ``epoch`` names the sender's life: a camera (and the pose consumer, for its command ids) draws a new
    one each time its process starts, so ids of two lives never collide however the process was
    restarted (``pomona up``, systemd, by hand). Frames are identified by ``(camera, epoch, frame_id)``;
    a reply (detections, drops, grasps, arm status) carries the epoch of what it answers. 0 is a sender
    that predates epochs (added in v1 at the end, with a default).
    """

    schema: str
    version: int
    robot: str
    camera: str
    frame_id: int
    stamp_ns: int
    trail: list[StageStamp] = field(default_factory=list)
    epoch: int = 0

    def check(self) -> None:
        if self.frame_id < 0 or self.stamp_ns < 0:
            raise ValueError("frame_id and stamp_ns must be >= 0")
        if self.frame_id > MAX_ID or self.epoch < 0 or self.epoch > MAX_ID:
            raise ValueError(f"frame_id and epoch must be in 0..{MAX_ID}")
        if len(self.trail) > 32:
            raise ValueError("timing trail longer than 32 stages")


@dataclass(kw_only=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; ``distortion`` is the OpenCV coefficient vector (k1, k2, p1, p2, k3, ...)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: np.ndarray = array_field("<f8", (None,), default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"

    def check(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and 0 < self.width <= 8192 and 0 < self.height <= 8192):
            raise ValueError("intrinsics need fx, fy > 0 and 0 < width, height <= 8192")
        if self.distortion.shape[0] > 14:
            raise ValueError("distortion has more than 14 coefficients")
        if self.distortion_model not in DISTORTION_MODELS:
            raise ValueError(f"distortion_model {self.distortion_model!r} is not one of {DISTORTION_MODELS}")


@dataclass(kw_only=True)
class Frame:
    """An RGB-D frame, depth aligned to colour. ``depth * depth_scale_m`` is metres; 0 = no reading."""

    SCHEMA = "pomona.Frame"

    header: Header
    color: np.ndarray = array_field("|u1", (None, None, 3))  # (H, W, 3) RGB
    depth: np.ndarray = array_field("<u2", (None, None))  # (H, W)
    depth_scale_m: float = 0.001
    intrinsics: CameraIntrinsics | None = None
    T_base_camera: np.ndarray | None = array_field("<f8", (4, 4), default=None)
    # A frame compressed for a link (issue 34, as ROS image_transport's "compressed"): the colour as JPEG
    # and the depth as zstd of its raw little-endian uint16 (lossless); ``color`` and ``depth`` are then
    # empty (0x0) and the size is the intrinsics'. Raw when None (same host: shared memory).
    color_jpeg: np.ndarray | None = array_field("|u1", (None,), default=None)
    depth_zstd: np.ndarray | None = array_field("|u1", (None,), default=None)

    @property
    def compressed(self) -> bool:
        return self.color_jpeg is not None or self.depth_zstd is not None

    def check(self) -> None:
        if self.compressed:
            if self.color_jpeg is None or self.depth_zstd is None:
                raise ValueError("a compressed frame needs both color_jpeg and depth_zstd")
            if self.color.size or self.depth.size:
                raise ValueError("a compressed frame's color and depth arrays must be empty")
            if self.intrinsics is None:
                raise ValueError("intrinsics are missing")
            if not 0 < self.depth_scale_m < 1:
                raise ValueError("depth_scale_m must be in (0, 1)")
            return
        h, w = self.color.shape[:2]
        if self.depth.shape != (h, w):
            raise ValueError(f"depth shape {self.depth.shape} does not match colour {(h, w)}")
        if self.intrinsics is None:
            raise ValueError("intrinsics are missing")
        if (self.intrinsics.width, self.intrinsics.height) != (w, h):
            raise ValueError(
                f"intrinsics size {self.intrinsics.width}x{self.intrinsics.height} is not {w}x{h}"
            )
        if not 0 < self.depth_scale_m < 1:
            raise ValueError("depth_scale_m must be in (0, 1)")


@dataclass(kw_only=True)
class PackedMask:
    """A binary mask cropped to its box: ``bits`` is ``np.packbits`` of the (height, width) crop, row-major.

    The crop's top-left pixel is (x0, y0) in the full image.
    """

    x0: int
    y0: int
    width: int
    height: int
    bits: np.ndarray = array_field("|u1", (None,))

    def check(self) -> None:
        if min(self.x0, self.y0, self.width, self.height) < 0 or self.width * self.height > 8192 * 8192:
            raise ValueError("mask origin and size must be >= 0 and bounded")
        if self.bits.shape[0] != (self.width * self.height + 7) // 8:
            raise ValueError(f"{self.bits.shape[0]} mask bytes for a {self.width}x{self.height} crop")

    @classmethod
    def from_full(cls, mask: np.ndarray) -> PackedMask:
        """(H, W) bool full-image mask -> packed crop (empty mask -> 0x0 crop)."""
        return cls.from_crop(mask, 0, 0)

    @classmethod
    def from_crop(cls, mask: np.ndarray, x0: int, y0: int) -> PackedMask:
        """(h, w) bool mask whose pixel (r, c) is (x0 + c, y0 + r) of the full image -> packed crop to the
        mask's extent, the same message ``from_full`` gives for the full image (empty mask -> 0x0 crop)."""
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        if rows.size == 0:
            return cls(x0=0, y0=0, width=0, height=0, bits=np.zeros(0, np.uint8))
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        crop = np.ascontiguousarray(mask[r0:r1, c0:c1], dtype=bool)
        return cls(
            x0=int(x0) + c0, y0=int(y0) + r0, width=c1 - c0, height=r1 - r0, bits=np.packbits(crop.ravel())
        )

    def to_crop(self) -> np.ndarray:
        """The (height, width) bool crop; pixel (r, c) is (x0 + c, y0 + r) of the full image."""
        n = self.width * self.height
        return np.unpackbits(self.bits, count=n).reshape(self.height, self.width).astype(bool)

    def to_full(self, height: int, width: int) -> np.ndarray:
        """The (height, width) bool full-image mask; pixels outside the image are cut off."""
        full = np.zeros((height, width), dtype=bool)
        if self.width == 0 or self.height == 0:
            return full
        crop = np.unpackbits(self.bits, count=self.width * self.height).reshape(self.height, self.width)
        y1, x1 = min(self.y0 + self.height, height), min(self.x0 + self.width, width)
        if y1 > self.y0 and x1 > self.x0:
            full[self.y0 : y1, self.x0 : x1] = crop[: y1 - self.y0, : x1 - self.x0].astype(bool)
        return full


@dataclass(kw_only=True)
class DepthCrop:
    """The frame's aligned depth under one detection's box: ``depth`` (height, width) uint16 in units of the
    frame's ``depth_scale_m`` (0 = no reading); ``depth[r, c]`` is frame pixel (x0 + c, y0 + r)."""

    x0: int
    y0: int
    depth: np.ndarray = array_field("<u2", (None, None))

    def check(self) -> None:
        if self.x0 < 0 or self.y0 < 0:
            raise ValueError("depth crop origin must be >= 0")

    @classmethod
    def under_box(cls, depth: np.ndarray, box_xyxy: np.ndarray) -> DepthCrop:
        """The (H, W) depth pixels the box (x0, y0, x1, y1) touches: floor/ceil, clipped to the image."""
        h, w = depth.shape
        x0, y0 = min(max(int(np.floor(box_xyxy[0])), 0), w), min(max(int(np.floor(box_xyxy[1])), 0), h)
        x1, y1 = min(max(int(np.ceil(box_xyxy[2])), x0), w), min(max(int(np.ceil(box_xyxy[3])), y0), h)
        return cls(x0=x0, y0=y0, depth=np.ascontiguousarray(depth[y0:y1, x0:x1]))


@dataclass(kw_only=True)
class Instance:
    """One detected fruit: box (x0, y0, x1, y1) in pixels of the frame, score in [0, 1], class, mask;
    ``depth`` the frame's depth under the box (so cloud processing needs no copy of the frame)."""

    box_xyxy: np.ndarray = array_field("<f4", (4,))
    score: float = 0.0
    class_id: int = 0
    mask: PackedMask | None = None
    depth: DepthCrop | None = None

    def check(self) -> None:
        if not 0.0 <= self.score <= 1.0:
            raise ValueError(f"score {self.score} outside [0, 1]")


@dataclass(kw_only=True)
class Detections:
    """Dasnet's output for one frame. ``model`` names the model file/version that produced it.

    The frame's camera facts ride along for the stages after recognition: ``depth_scale_m``,
    ``intrinsics`` and ``T_base_camera`` (the camera mounting, None when the camera does not know it),
    copied from the Frame. Detections written before these fields existed decode with None/defaults.
    """

    SCHEMA = "pomona.Detections"

    header: Header
    image_width: int
    image_height: int
    instances: list[Instance] = field(default_factory=list)
    model: str = ""
    T_base_camera: np.ndarray | None = array_field("<f8", (4, 4), default=None)  # the Frame's, passed on
    depth_scale_m: float = 0.001
    intrinsics: CameraIntrinsics | None = None
    # The frame's whole depth, every ``scene_stride_px``-th pixel of every ``scene_stride_px``-th row
    # (x0 = y0 = 0): what the camera saw around the boxes (leaves, branches, fruit no box holds), for the
    # approach's occupancy check. None / 0: not sent (and Detections written before these fields).
    scene_depth: DepthCrop | None = None
    scene_stride_px: int = 0

    def check(self) -> None:
        if not 0 < self.depth_scale_m < 1:
            raise ValueError("depth_scale_m must be in (0, 1)")
        if self.scene_stride_px < 0 or (self.scene_depth is not None and self.scene_stride_px == 0):
            raise ValueError("scene_depth needs scene_stride_px >= 1")
        if self.intrinsics is not None and (self.intrinsics.width, self.intrinsics.height) != (
            self.image_width,
            self.image_height,
        ):
            raise ValueError("intrinsics size does not match image_width x image_height")


@dataclass(kw_only=True)
class FruitCloud:
    """One fruit's filtered, sampled cloud: ``points`` (N, 3) metres; ``centre_m`` is their mean."""

    detection_index: int
    points: np.ndarray = array_field("<f4", (None, 3))
    centre_m: np.ndarray = array_field("<f4", (3,))
    n_raw: int = 0
    n_filtered: int = 0
    n_voxel: int = 0
    box_xyxy: np.ndarray = array_field("<f4", (4,), default_factory=lambda: np.zeros(4, np.float32))
    score: float = 0.0


@dataclass(kw_only=True)
class RejectedFruit:
    """A detection that did not become a cloud, with a low-cardinality reason (e.g. ``too_few_points``)."""

    detection_index: int
    reason: str


@dataclass(kw_only=True)
class FruitClouds:
    SCHEMA = "pomona.FruitClouds"

    header: Header
    clouds: list[FruitCloud] = field(default_factory=list)
    rejected: list[RejectedFruit] = field(default_factory=list)
    n_detections: int = 0
    T_base_camera: np.ndarray | None = array_field("<f8", (4, 4), default=None)  # the Frame's, passed on
    # What the camera saw near the fruit (within reach of a gripper's approach), decimated to one point
    # per voxel: camera optical frame, metres (empty: none sent, or clouds written before this field).
    obstacle_points_m: np.ndarray = array_field(
        "<f4", (None, 3), default_factory=lambda: np.zeros((0, 3), np.float32)
    )


@dataclass(kw_only=True)
class Grasp:
    """Sphere and grasp pose of one fruit, camera optical frame.

    ``position_m`` is the grasp position (visible-part centre); ``theta_rad``/``phi_rad`` per
    ``services.runtime.geometry``; ``T_camera_grasp`` the 4x4 pose (x axis = approach direction);
    ``T_base_grasp`` the same in the robot base frame when ``T_base_camera`` is known.
    ``method`` is ``pointnet``, ``ransac`` or ``hough``; ``flags`` lists quality issues (empty = good).
    """

    detection_index: int
    centre_m: np.ndarray = array_field("<f4", (3,))
    radius_m: float = 0.0
    position_m: np.ndarray = array_field("<f4", (3,))
    theta_rad: float = 0.0
    phi_rad: float = 0.0
    T_camera_grasp: np.ndarray = array_field("<f8", (4, 4))
    T_base_grasp: np.ndarray | None = array_field("<f8", (4, 4), default=None)
    method: str = "pointnet"
    valid: bool = True
    flags: list[str] = field(default_factory=list)
    score: float = 0.0

    def check(self) -> None:
        if self.radius_m < 0:
            raise ValueError("radius_m < 0")
        if abs(self.theta_rad) > math.pi or abs(self.phi_rad) > math.pi:
            raise ValueError("angles outside [-pi, pi]")


@dataclass(kw_only=True)
class GraspPoses:
    SCHEMA = "pomona.GraspPoses"

    header: Header
    grasps: list[Grasp] = field(default_factory=list)
    # FruitClouds.obstacle_points_m passed on (camera optical frame) with the frame's camera mounting:
    # the pose consumer's occupancy map of the canopy.
    obstacle_points_m: np.ndarray = array_field(
        "<f4", (None, 3), default_factory=lambda: np.zeros((0, 3), np.float32)
    )
    T_base_camera: np.ndarray | None = array_field("<f8", (4, 4), default=None)


@dataclass(kw_only=True)
class FrameDropped:
    """A stage gave up on a frame: ``reason`` is low-cardinality (``stale``, ``busy``, ``bad_input``, ...).

    Every frame ends as a GraspPoses or as one of these, so the pose consumer can account for all of them.
    """

    SCHEMA = "pomona.FrameDropped"

    header: Header
    stage: str
    reason: str
    detail: str = ""


@dataclass(kw_only=True)
class ArmCommand:
    """Pick one fruit: go to ``T_base_grasp`` (robot base frame) and detach."""

    SCHEMA = "pomona.ArmCommand"

    header: Header
    command_id: int
    target_id: int
    T_base_grasp: np.ndarray = array_field("<f8", (4, 4))
    radius_m: float = 0.0
    approach_speed_m_s: float = 0.1
    # When the commander put it (wall clock, ns): the arm refuses a command older than its
    # max_command_age_s (a replay, a late delivery). ``header.stamp_ns`` stays the pose's capture time.
    # 0: a sender that predates it (the arm then ages it by the capture stamp).
    sent_ns: int = 0


@dataclass(kw_only=True)
class ArmStatus:
    """What the arm did with a command: ``state`` in accepted, executing, succeeded, failed, rejected."""

    SCHEMA = "pomona.ArmStatus"

    header: Header
    command_id: int
    state: str
    reason: str = ""
    duration_s: float = 0.0

    def check(self) -> None:
        if self.state not in ARM_STATES:
            raise ValueError(f"state {self.state!r} not in {ARM_STATES}")


ARM_STATES = ("accepted", "executing", "succeeded", "failed", "rejected")


@dataclass(kw_only=True)
class ArmHeartbeat:
    """The arm's deadman input: the pose consumer sends one every ``period`` while it runs; the arm
    controller stops a moving arm when neither a command nor a heartbeat came within its deadline.

    After such a stop the arm stays disarmed (commands rejected, reason ``disarmed``) until a heartbeat
    with ``rearm`` true: an explicit decision (``pomona arm rearm``), never sent automatically.
    ``sender`` is the instance that sent it; ``seq`` counts up per sender.
    """

    SCHEMA = "pomona.ArmHeartbeat"

    header: Header
    sender: str
    seq: int = 0
    rearm: bool = False


ARM_TERMINAL_STATES = ("succeeded", "failed", "rejected")  # the command is over


@dataclass(kw_only=True)
class FramesSkipped:
    """A camera's frame ids ``first_skipped_id..last_skipped_id`` (inclusive) were never sent.

    A camera restarted by the launcher continues after a gap (so old and new frames never share an id)
    and says so once, at start: a frame ledger skips these ids (an outcome that does come for one is still
    counted; a missing one is not ``lost``). ``header.frame_id`` is the new life's first frame id.
    """

    SCHEMA = "pomona.FramesSkipped"

    header: Header
    first_skipped_id: int
    last_skipped_id: int
    reason: str = "restart"


@dataclass(kw_only=True)
class TrueApple:
    """The generator's truth of one apple of the simulated tree, robot base frame, metres.

    ``apple_id`` is stable for the tree's life. ``grasp_position_m`` is the mean of the apple's true
    visible surface points in this frame (the grasp position the estimator is trained to find);
    ``approach`` the unit vector from it to the centre (the way the gripper moves in).
    ``visible_fraction`` as orchard_sim.AppleTruth (0 when hidden).
    """

    apple_id: int
    centre_m: np.ndarray = array_field("<f8", (3,))
    radius_m: float = 0.0
    grasp_position_m: np.ndarray = array_field("<f8", (3,))
    approach: np.ndarray = array_field("<f8", (3,))
    visible_fraction: float = 0.0
    n_visible_px: int = 0
    angles_clipped: bool = False


@dataclass(kw_only=True)
class SimTruth:
    """Simulation only: what the synthetic camera's frame ``header.frame_id`` really shows.

    Every apple still on the tree (picked ones are gone), in the robot base frame. The simulated arm
    judges picks against it; evaluation tools score the loop with it. A real camera never sends it.
    ``station`` is the platform stop (tree index) the frame was taken at, -1 while moving.
    """

    SCHEMA = "pomona.SimTruth"

    header: Header
    scene_seed: int
    station: int = 0
    T_base_camera: np.ndarray = array_field("<f8", (4, 4))
    apples: list[TrueApple] = field(default_factory=list)


@dataclass(kw_only=True)
class TrackedFruit:
    """One grasp of a GraspPoses message and the persistent fruit id the tracker gave it.

    ``position_m`` is the fruit's sphere centre in the robot base frame (the tracker's estimate).
    """

    detection_index: int
    fruit_id: int
    position_m: np.ndarray = array_field("<f8", (3,))
    # The yield count's fruit (pose_consumer.tracking): given once a track is seen in ``count_hits``
    # frames, confirmed or not, kept across gaps and stations; 0: not counted (yet), or a double box.
    count_id: int = 0


@dataclass(kw_only=True)
class FruitTracks:
    """The pose consumer's fruit tracking for one processed frame (same header frame id).

    ``n_counted`` is the number of distinct fruits counted so far (the yield estimate): the count ids
    given, less ``merged_count_ids`` retired so far.
    """

    SCHEMA = "pomona.FruitTracks"

    header: Header
    fruits: list[TrackedFruit] = field(default_factory=list)
    n_counted: int = 0
    # Fruit ids the arm will not be sent to now: every approach the gripper may take runs into what
    # the camera sees (a known fruit or the canopy's occupancy). Skipped, counted ``blocked``.
    blocked_ids: list[int] = field(default_factory=list)
    # Count ids folded into another this frame (two tracks that were one fruit): counted once.
    merged_count_ids: list[int] = field(default_factory=list)


@dataclass(kw_only=True)
class CameraStatus:
    """A camera life's own count of the frames it sent: said every second and once more, ``final``, when
    the life ends. ``header.epoch`` names the life; ids ``first_frame_id..header.frame_id - 1`` were
    sent (``header.frame_id`` is the next id). A launcher's or observer's "frames sent" is the sum over the
    lives it heard, so it is this run's, whatever a log file holds."""

    SCHEMA = "pomona.CameraStatus"

    header: Header
    frames_sent: int
    first_frame_id: int = 0
    final: bool = False

    def check(self) -> None:
        if self.frames_sent < 0 or self.first_frame_id < 0:
            raise ValueError("frames_sent and first_frame_id must be >= 0")


MESSAGE_TYPES = (
    Frame,
    Detections,
    FruitClouds,
    GraspPoses,
    FrameDropped,
    ArmCommand,
    ArmStatus,
    SimTruth,
    FruitTracks,
    ArmHeartbeat,
    FramesSkipped,
    CameraStatus,
)


def make_header(
    schema: str, robot: str, camera: str, frame_id: int, stamp_ns: int, trail=None, epoch: int = 0
) -> Header:
    return Header(
        schema=schema,
        version=VERSION,
        robot=robot,
        camera=camera,
        frame_id=frame_id,
        stamp_ns=stamp_ns,
        trail=list(trail or []),
        epoch=epoch,
    )


def reply_header(header: Header, schema: str, trail=None) -> Header:
    """The header of a message about ``header``'s frame: same robot, camera, epoch, frame id and capture
    stamp (``trail``: the given one, else ``header``'s)."""
    return make_header(
        schema,
        header.robot,
        header.camera,
        header.frame_id,
        header.stamp_ns,
        header.trail if trail is None else trail,
        epoch=header.epoch,
    )


def new_epoch() -> int:
    """A fresh life id: nanoseconds since the Unix epoch at start-up (> 0, distinct per restart)."""
    return time.time_ns()
