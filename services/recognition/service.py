from __future__ import annotations

import logging
import time
from pathlib import Path

from proto.v1 import keys
from proto.v1 import messages as m
from services.recognition.config import RecognitionConfig
from services.runtime.bus import Bus
from services.runtime.paths import models_dir
from services.runtime.service import Stage

log = logging.getLogger(__name__)


def detections_message(
    header: m.Header, result, image_hw: tuple[int, int], model_name: str
) -> list[m.Instance]:
    """RecognitionResult -> wire instances with packed masks cropped to their extent."""
    instances = []
    for i in range(len(result.scores)):
        instances.append(
            m.Instance(
                box_xyxy=result.boxes_xyxy[i].astype("float32"),
                score=float(min(max(result.scores[i], 0.0), 1.0)),
                class_id=int(result.class_ids[i]),
                mask=m.PackedMask.from_full(result.masks[i]),
            )
        )
    return instances


class Recognition(Stage):
    name = "recognition"
    input_topic = keys.FRAME
    output_topic = keys.DETECTIONS
    downstream = "cloud_processing"

    def __init__(self, cfg: RecognitionConfig, bus: Bus | None = None, model=None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.model = model

    def load(self) -> None:
        if self.model is None:
            from services.recognition.model import DasnetModel

            path = Path(self.cfg.model_path) if self.cfg.model_path else models_dir() / "dasnet.onnx"
            self.model = DasnetModel.load(
                path,
                intra_op_threads=self.cfg.intra_op_threads,
                score_threshold=None if self.cfg.score_threshold < 0 else self.cfg.score_threshold,
                inference=self.cfg.inference,
                tile_overlap_px=self.cfg.tile_overlap_px,
            )
            log.info(
                "loaded %s (input %s px, frame scale %.3f, %s)",
                path,
                self.model.input_size,
                self.model.frame_scale,
                self.model.mode,
            )

    def process(self, frame: m.Frame, recv_ns: int) -> None:
        age_s = (time.time_ns() - frame.header.stamp_ns) / 1e9
        if age_s > self.cfg.max_age_s:
            self.report_drop(frame.header, "stale", f"{age_s:.2f} s old on arrival")
            return
        result = self.model.detect(frame.color)
        if len(result.scores) == 0:
            self.report_drop(frame.header, "no_fruit")
            return
        h, w = frame.color.shape[:2]
        self.publish(
            m.Detections(
                header=self.stamp(frame.header, recv_ns, m.Detections.SCHEMA),
                image_width=w,
                image_height=h,
                instances=detections_message(frame.header, result, (h, w), ""),
                model=str(self.model.path.name),
                T_base_camera=frame.T_base_camera,
            )
        )
