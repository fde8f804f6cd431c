from __future__ import annotations

import logging
import time

import numpy as np
from prometheus_client import Histogram

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.camera_ingest.config import CameraIngestConfig
from services.camera_ingest.sources import MissedFrameError, RawFrame, Source, make_source
from services.runtime.bus import Bus
from services.runtime.geometry import default_T_base_camera
from services.runtime.graph import PipelineFileError, load_pipeline
from services.runtime.image_transport import FrameCodec, is_remote, place_of_instance
from services.runtime.metrics import CAMERA_SOURCE_SECONDS, LINK_ENCODE_SECONDS, STAGE_BUCKETS_S
from services.runtime.service import Dispatcher, Service

log = logging.getLogger(__name__)


# The camera's publish stamp is written after the frame is encoded (encoding is the camera's work, not
# bus time): the frame is encoded with this placeholder, which msgpack writes as a uint64 (0xcf and 8
# bytes) exactly as it writes any wall-clock ns time, and the 8 bytes are then overwritten in place.
PUB_NS_PLACEHOLDER = 2**63 - 7
_PLACEHOLDER_BYTES = b"\xcf" + PUB_NS_PLACEHOLDER.to_bytes(8, "big")


def build_frame(
    raw: RawFrame,
    robot: str,
    camera: str,
    frame_id: int,
    instance: str,
    T_base_camera: np.ndarray | None,
    epoch: int = 0,
    pub_ns: int | None = None,
) -> m.Frame:
    """The Frame message of ``raw``; its trail's ``pub_ns`` is ``pub_ns`` (default: now)."""
    pub_ns = time.time_ns() if pub_ns is None else pub_ns
    trail = [m.StageStamp(stage="camera_ingest", instance=instance, recv_ns=raw.stamp_ns, pub_ns=pub_ns)]
    return m.Frame(
        header=m.make_header(m.Frame.SCHEMA, robot, camera, frame_id, raw.stamp_ns, trail, epoch=epoch),
        color=raw.color,
        depth=raw.depth,
        depth_scale_m=raw.depth_scale_m,
        intrinsics=raw.intrinsics,
        T_base_camera=T_base_camera,
    )


def encode_stamped(frame: m.Frame) -> bytearray:
    """``frame`` (built with ``pub_ns=PUB_NS_PLACEHOLDER``) encoded, then its publish stamp set to now, in
    the payload and in ``frame`` (no second copy of the pixels)."""
    payload = codec.encode_mutable(frame)
    # The header is the message's first field and the trail ends it: the placeholder is in the first KiB.
    at = payload.find(_PLACEHOLDER_BYTES, 0, 4096)
    if at < 0:  # an explicit check: an assert would vanish under python -O
        raise RuntimeError("the frame's publish-stamp placeholder is not in its header")
    pub_ns = time.time_ns()
    payload[at + 1 : at + 9] = pub_ns.to_bytes(8, "big")
    frame.header.trail[-1].pub_ns = pub_ns
    return payload


STATUS_EVERY_S = 1.0  # a CameraStatus at most this often while frames flow (and a final one at the end)
FINAL_STATUS_WAIT_S = 0.2  # the final, reliable status leaves before the session closes


class CameraIngest(Service):
    name = "camera_ingest"

    def __init__(self, cfg: CameraIngestConfig, bus: Bus | None = None, source: Source | None = None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.source = source
        self.frame_id = cfg.first_frame_id
        # This life's id: with it, frames of a restarted camera never pass for an earlier life's, whoever
        # restarted it (frame ids may start again at 0 under systemd).
        self.epoch = m.new_epoch()
        self.sent = 0  # frames published (to a worker, or reported no_worker): the camera's own count
        self.T_base_camera = (
            np.array(cfg.T_base_camera, float) if cfg.T_base_camera else default_T_base_camera()
        )
        self._next_s = 0.0
        self._status_at = 0.0  # monotonic time of the last CameraStatus
        self.exhausted = False
        self._last_miss_log_s = 0.0

    def setup(self) -> None:
        # Before the capture stamp, so outside end-to-end: the synthetic camera's rendering time.
        self.source_seconds = Histogram(
            CAMERA_SOURCE_SECONDS,
            "Time the camera source spent making one image (rendering, decoding) before its capture stamp",
            ("service", "instance"),
            buckets=STAGE_BUCKETS_S,
            registry=self.metrics.registry,
        ).labels(self.name, self.instance)
        if self.source is None:
            self.source = make_source(self.cfg.source, self.cfg)
        pipeline = load_pipeline()
        target = pipeline.dispatch_target(self.name)
        if target is None:  # an explicit check: an assert would vanish under python -O
            raise PipelineFileError(f"{pipeline.path}: camera_ingest must send to a scalable stage")
        self.dispatcher = Dispatcher(self.bus, self.robot, target)
        self._handles.append(self.dispatcher)
        self.place = place_of_instance(self.name, self.instance)
        self.frame_codec = FrameCodec(self.cfg.link)
        self.link_encode_seconds = Histogram(
            LINK_ENCODE_SECONDS,
            "Time the camera spent compressing a frame for a worker on another box (JPEG + zstd)",
            ("service", "instance"),
            buckets=STAGE_BUCKETS_S,
            registry=self.metrics.registry,
        ).labels(self.name, self.instance)
        deadline = time.monotonic() + self.cfg.first_worker_wait_s
        while not self.dispatcher.live() and time.monotonic() < deadline and not self.stop_event.is_set():
            time.sleep(0.02)
        self._announce_gap()
        # (command epoch, command id) -> grasp position, base frame: ids restart with each pose consumer
        # life, so an id alone could match an old life's status to a new command.
        self._pick_positions: dict[tuple[int, int], np.ndarray] = {}
        self.removed_apples: list[int] = []
        if hasattr(self.source, "remove_picked"):
            # The closed loop, over the bus: what the arm reports as picked leaves the simulated tree.
            arm = (keys.ARM_COMMAND, self._on_command), (keys.ARM_STATUS, self._on_status)
            for topic, handler in arm:
                self.subscribe(topic, topic.any_key(self.robot, self.camera), handler, count_in=False)

    def _announce_gap(self) -> None:
        """Say once, reliably, which ids this life skipped (after the wait for a worker: by then the
        session has the router's subscriptions, so the ledgers listening get it)."""
        lo, hi = self.cfg.skipped_from_id, self.cfg.first_frame_id - 1
        if lo < 0 or hi < lo:
            return
        msg = m.FramesSkipped(
            header=m.make_header(
                m.FramesSkipped.SCHEMA,
                self.robot,
                self.camera,
                self.cfg.first_frame_id,
                time.time_ns(),
                epoch=self.epoch,
            ),
            first_skipped_id=lo,
            last_skipped_id=hi,
        )
        self.bus.put(keys.FRAMES_SKIPPED, self.key(keys.FRAMES_SKIPPED), codec.encode(msg))
        log.info("frame ids %d..%d skipped (a restart's gap): said on %s", lo, hi, keys.FRAMES_SKIPPED.name)

    def _on_command(self, cmd: m.ArmCommand, key: str, recv_ns: int) -> None:
        self._pick_positions[(cmd.header.epoch, cmd.command_id)] = np.asarray(cmd.T_base_grasp, float)[:3, 3]
        while len(self._pick_positions) > 256:
            self._pick_positions.pop(next(iter(self._pick_positions)))

    def _on_status(self, status: m.ArmStatus, key: str, recv_ns: int) -> None:
        if status.state != "succeeded":
            return
        p = self._pick_positions.pop((status.header.epoch, status.command_id), None)
        if p is None:
            self.metrics.bad("unknown_command")
            log.warning("arm reports command %d succeeded, which this camera never saw", status.command_id)
            return
        apple_id = self.source.remove_picked(p)
        if apple_id is None:
            log.warning(
                "pick %d succeeded at %s but no apple of the tree is there", status.command_id, p.round(3)
            )
        else:
            self.removed_apples.append(apple_id)

    def _count_rejected(self) -> None:
        """A ROS 2 source's unusable messages, by reason, in pomona_bad_messages_total."""
        take = getattr(self.source, "take_rejected", None)
        for reason, n in (take() if take is not None else {}).items():
            for _ in range(n):
                self.metrics.bad(reason)

    def publish_one(self) -> bool:
        """Read and publish one frame; False when the source is exhausted."""
        try:
            raw = self.source.read()
        except MissedFrameError as exc:
            self._count_rejected()
            # No frame, so no frame id: counted here; the next read may well succeed.
            self.metrics.drop("camera_missed")
            now = time.monotonic()
            if now - self._last_miss_log_s > 5.0:
                self._last_miss_log_s = now
                log.warning("camera missed a frame (counted as camera_missed): %s", exc)
            return True
        self._count_rejected()
        if raw is None:
            return False
        self.source_seconds.observe(raw.source_s)
        t0 = time.perf_counter()
        T_base_camera = raw.T_base_camera if raw.T_base_camera is not None else self.T_base_camera
        frame = build_frame(
            raw,
            self.robot,
            self.camera,
            self.frame_id,
            self.instance,
            T_base_camera,
            self.epoch,
            pub_ns=PUB_NS_PLACEHOLDER,
        )
        self.frame_id += 1
        self.sent += 1
        worker = self.dispatcher.choose(frame.header.frame_id, self.camera)
        payload = encode_stamped(self._for_link(frame, worker))
        if worker is None:
            self.bus.put(keys.FRAME, self.key(keys.FRAME), payload)
            self.report_drop(frame.header, "no_worker", "no live instance of the next stage")
        else:
            self.bus.put(keys.FRAME, keys.FRAME.worker_key(self.robot, self.camera, worker), payload)
            self.metrics.count_out()
        if raw.truth is not None:
            # After the frame: a listener that has the truth of frame k knows frame k was sent.
            truth = raw.truth
            truth.header = m.reply_header(frame.header, m.SimTruth.SCHEMA, trail=[])
            self.bus.put(keys.SIM_TRUTH, self.key(keys.SIM_TRUTH), codec.encode(truth))
        self.metrics.observe_processing(time.perf_counter() - t0)
        last = bool(self.cfg.max_frames) and self.sent == self.cfg.max_frames
        if last or time.monotonic() - self._status_at >= STATUS_EVERY_S:
            self.say_status()  # at once after the last of max_frames: a launcher waits for that word
        return True

    def _for_link(self, frame: m.Frame, worker: str | None) -> m.Frame:
        """``frame`` compressed when it goes to a worker on another box or host (config ``link``)."""
        how = self.cfg.link.compress
        if how == "never" or worker is None:
            return frame
        if how == "remote" and not is_remote(self.place, self.dispatcher.service, worker):
            return frame
        t0 = time.perf_counter()
        out = self.frame_codec.compress(frame)
        self.link_encode_seconds.observe(time.perf_counter() - t0)
        return out

    def say_status(self, final: bool = False) -> None:
        """This life's count on the bus (reliable): what a launcher or observer reports as frames sent."""
        self._status_at = time.monotonic()
        msg = m.CameraStatus(
            header=m.make_header(
                m.CameraStatus.SCHEMA,
                self.robot,
                self.camera,
                self.frame_id,
                time.time_ns(),
                epoch=self.epoch,
            ),
            frames_sent=self.sent,
            first_frame_id=self.cfg.first_frame_id,
            final=final,
        )
        self.bus.put(keys.CAMERA_STATUS, self.key(keys.CAMERA_STATUS), codec.encode(msg))

    def step(self) -> None:
        if self.exhausted or (self.cfg.max_frames and self.sent >= self.cfg.max_frames):
            self.dispatch_inbox(0.1)
            return
        now = time.monotonic()
        if now < self._next_s:
            self.dispatch_inbox(min(0.1, self._next_s - now))
            return
        # Fixed-rate schedule; if we fall behind we skip ahead rather than burst.
        self._next_s = max(self._next_s + 1.0 / self.cfg.rate_hz, now)
        # A camera slower than its rate never waits above: what came in (the arm's picks, which leave
        # the simulated tree) is handled here, before the next frame is made, or its inbox fills.
        self.drain_inbox()
        if not self.publish_one():
            log.info("source exhausted after %d frames", self.frame_id)
            self.exhausted = True

    def teardown(self) -> None:
        if self._bus is not None and hasattr(self, "dispatcher"):  # the life started: it says its count
            self.say_status(final=True)
            time.sleep(FINAL_STATUS_WAIT_S)
        log.info(
            "camera_ingest sent %d frames (ids %d..%d)", self.sent, self.cfg.first_frame_id, self.frame_id - 1
        )
        if self.source is not None:
            self.source.close()
