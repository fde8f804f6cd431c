from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from prometheus_client import Histogram

from proto.errors import DecodeError
from proto.v1 import keys
from proto.v1 import messages as m
from services.recognition.config import RecognitionConfig
from services.runtime import metrics as mn
from services.runtime.bus import Bus
from services.runtime.image_transport import decompress
from services.runtime.metrics import LINK_DECODE_SECONDS, STAGE_BUCKETS_S
from services.runtime.service import Stage

log = logging.getLogger(__name__)


def detections_message(
    frame: m.Frame, result, header: m.Header, model_name: str, scene_stride_px: int = 0
) -> m.Detections:
    """RecognitionResult on ``frame`` -> the wire Detections: per instance the box, the score clamped to
    [0, 1], the mask (a ``BoxMask``, packed from its crop to its extent) and the frame's depth under box and
    mask; the frame's camera facts (depth scale, intrinsics, mounting) copied along; with
    ``scene_stride_px`` the whole depth decimated by it. ``header`` is the outgoing header."""
    h, w = frame.color.shape[:2]
    instances = []
    for i in range(len(result.scores)):
        box = result.boxes_xyxy[i].astype(np.float32)
        bm = result.masks[i]
        mask = m.PackedMask.from_crop(bm.mask, bm.x0, bm.y0)
        # The crop covers the box and the mask both, so every mask pixel has its depth.
        region = box.astype(np.float64)
        if mask.width and mask.height:
            region = np.array(
                [
                    min(region[0], mask.x0),
                    min(region[1], mask.y0),
                    max(region[2], mask.x0 + mask.width),
                    max(region[3], mask.y0 + mask.height),
                ]
            )
        instances.append(
            m.Instance(
                box_xyxy=box,
                score=float(min(max(result.scores[i], 0.0), 1.0)),
                class_id=int(result.class_ids[i]),
                mask=mask,
                depth=m.DepthCrop.under_box(frame.depth, region),
            )
        )
    return m.Detections(
        header=header,
        image_width=w,
        image_height=h,
        instances=instances,
        model=model_name,
        depth_scale_m=frame.depth_scale_m,
        intrinsics=frame.intrinsics,
        T_base_camera=frame.T_base_camera,
        scene_depth=(
            m.DepthCrop(
                x0=0, y0=0, depth=np.ascontiguousarray(frame.depth[::scene_stride_px, ::scene_stride_px])
            )
            if scene_stride_px > 0
            else None
        ),
        scene_stride_px=max(scene_stride_px, 0),
    )


class Recognition(Stage):
    name = "recognition"
    input_topic = keys.FRAME
    output_topic = keys.DETECTIONS

    def __init__(self, cfg: RecognitionConfig, bus: Bus | None = None, model=None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.model = model

    def load(self) -> None:
        self.link_decode_seconds = Histogram(
            LINK_DECODE_SECONDS,
            "Time recognition spent decompressing a frame that crossed a link (JPEG + zstd)",
            ("service", "instance"),
            buckets=STAGE_BUCKETS_S,
            registry=self.metrics.registry,
        ).labels(self.name, self.instance)
        if self.model is None:
            from services.recognition.model import DasnetModel, default_model_path

            path = Path(self.cfg.model_path) if self.cfg.model_path else default_model_path()
            self.model = DasnetModel.load(
                path,
                intra_op_threads=self.cfg.intra_op_threads,
                score_threshold=None if self.cfg.score_threshold < 0 else self.cfg.score_threshold,
                inference=self.cfg.inference,
                tile_overlap_px=self.cfg.tile_overlap_px,
                allow_spinning=self.cfg.allow_spinning,
            )
            log.info(
                "loaded %s (input %s px, frame scale %.3f, %s)",
                path,
                self.model.input_size,
                self.model.frame_scale,
                self.model.mode,
            )

    def _process_incoming(self, message, key: str, recv_ns: int) -> None:
        """The frame taken, and with ``max_batch`` > 1 the frames already waiting from other cameras:
        one model call for them all (``process_batch``). Alone, the Stage's one-frame path."""
        extra = self.inbox.take(self.input_channel, self.cfg.max_batch - 1) if self.cfg.max_batch > 1 else []
        if not extra:
            super()._process_incoming(message, key, recv_ns)
            return
        batch = [(message, recv_ns), *((it.message, it.recv_ns) for it in extra)]
        gauge = self.metrics.in_progress.labels(self.name, self.instance)
        gauge.inc(len(batch))
        t0 = time.perf_counter()
        done: set[int] = set()
        try:
            self.process_batch(batch, done)
        except Exception as exc:  # as the Stage does per frame: every frame of the batch is accounted
            log.exception("%s: processing a batch of %d frames failed", self.name, len(batch))
            for i, (frame, _) in enumerate(batch):
                if i not in done:
                    self.report_drop(frame.header, "error", f"{type(exc).__name__}: {exc}")
        finally:
            gauge.dec(len(batch))
            elapsed_s = time.perf_counter() - t0  # each frame of the batch waited for all of it
            for _ in batch:
                self.metrics.observe_processing(elapsed_s)

    def process(self, frame: m.Frame, recv_ns: int) -> None:
        self.process_batch([(frame, recv_ns)], set())

    def _admit_frame(self, frame: m.Frame) -> m.Frame | None:
        """The frame ready for the model (decompressed), or None when it was dropped (stale, bad image)."""
        age_s = (time.time_ns() - frame.header.stamp_ns) / 1e9
        if age_s > self.cfg.max_age_s:
            self.report_drop(frame.header, "stale", f"{age_s:.2f} s old on arrival")
            return None
        if frame.compressed:  # from a camera on another box (image_transport)
            t0 = time.perf_counter()
            try:
                frame = decompress(frame, (self.cfg.common.max_frame_width, self.cfg.common.max_frame_height))
            except DecodeError as exc:
                self.metrics.bad(exc.reason)
                self.report_drop(frame.header, mn.BAD_IMAGE, str(exc))
                return None
            self.link_decode_seconds.observe(time.perf_counter() - t0)
        return frame

    def _detect(self, frames: list[m.Frame]) -> list:
        """One RecognitionResult per frame: one model call for the frames of the same network size when
        the model can batch (``detect_scaled_batch``), else one call each."""
        # a model without a scale choice (a stand-in) runs at its own scale
        scaled = self.cfg.scale.policy != "fixed" and hasattr(self.model, "detect_scaled")
        if len(frames) > 1 and hasattr(self.model, "detect_batch"):
            if not scaled:
                return self.model.detect_batch([f.color for f in frames])
            items = [
                (f.color, f.depth, f.depth_scale_m, f.intrinsics.fx if f.intrinsics is not None else None)
                for f in frames
            ]
            return [r for r, _ in self.model.detect_scaled_batch(items, self.cfg.scale)]
        if not scaled:
            return [self.model.detect(f.color) for f in frames]
        out = []
        for f in frames:
            fx = f.intrinsics.fx if f.intrinsics is not None else None
            out.append(self.model.detect_scaled(f.color, self.cfg.scale, f.depth, f.depth_scale_m, fx)[0])
        return out

    def process_batch(self, batch: list[tuple[m.Frame, int]], done: set[int]) -> None:
        """Frames (with their receipt time) -> one Detections each, or each counted dropped; ``done``
        receives the index of every frame accounted for (published or dropped)."""
        ready: list[tuple[int, m.Frame, int]] = []
        for i, (frame, recv_ns) in enumerate(batch):
            admitted = self._admit_frame(frame)
            if admitted is None:
                done.add(i)
            else:
                ready.append((i, admitted, recv_ns))
        results = self._detect([f for _, f, _ in ready]) if ready else []
        for (i, frame, recv_ns), result in zip(ready, results):
            if len(result.scores) == 0:
                self.report_drop(frame.header, "no_fruit")
            else:
                msg = detections_message(
                    frame, result, frame.header, str(self.model.path.name), self.cfg.scene_stride_px
                )
                # Stamped once the message is built: packing masks and cutting depth crops is
                # recognition's time, not the bus's.
                msg.header = self.stamp(frame.header, recv_ns, m.Detections.SCHEMA)
                self.publish(msg)
            done.add(i)
