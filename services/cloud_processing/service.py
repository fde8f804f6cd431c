from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict

import numpy as np

from proto.v1 import keys
from proto.v1 import messages as m
from services.cloud_processing.config import CloudProcessingConfig
from services.cloud_processing.core import fruit_clouds
from services.cloud_processing.preprocess import PreprocessConfig
from services.runtime.bus import Bus
from services.runtime.service import Stage

log = logging.getLogger(__name__)


class DepthCache:
    """The newest ``capacity`` frames' depth by frame id (bounded: the oldest is evicted)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._frames: OrderedDict[int, m.Frame] = OrderedDict()
        self._cond = threading.Condition()

    def put(self, frame: m.Frame) -> None:
        with self._cond:
            self._frames[frame.header.frame_id] = frame
            self._frames.move_to_end(frame.header.frame_id)
            while len(self._frames) > self.capacity:
                self._frames.popitem(last=False)
            self._cond.notify_all()

    def get(self, frame_id: int, timeout_s: float) -> m.Frame | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while frame_id not in self._frames:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._frames[frame_id]


class CloudProcessing(Stage):
    name = "cloud_processing"
    input_topic = keys.DETECTIONS
    output_topic = keys.CLOUDS
    downstream = "grasp_estimation"

    def __init__(self, cfg: CloudProcessingConfig, bus: Bus | None = None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.pre = PreprocessConfig(
            outlier_factor=cfg.outlier_factor,
            outlier_passes=cfg.outlier_passes,
            voxel_size_m=cfg.voxel_size_m,
            n_points=cfg.n_points,
            min_points=cfg.min_points,
        )
        self.depth = DepthCache(cfg.depth_cache_frames)

    def load(self) -> None:
        import open3d  # noqa: F401  (import once at start-up, not on the first frame)

        self.subscribe(keys.FRAME, keys.FRAME.any_key(self.robot, self.camera), self._on_frame)

    def _on_frame(self, frame: m.Frame, key: str, recv_ns: int) -> None:
        self.depth.put(frame)

    def process(self, det: m.Detections, recv_ns: int) -> None:
        frame = self.depth.get(det.header.frame_id, self.cfg.depth_wait_s)
        if frame is None:
            self.report_drop(det.header, "no_depth", "frame not in the depth cache")
            return
        if (det.image_height, det.image_width) != frame.depth.shape:
            self.report_drop(det.header, "bad_input", "detections size does not match the depth image")
            return
        # Seeded per frame: a frame's points (and so its grasps) do not depend on which frames came before
        # or which worker took it, so re-processing a recording reproduces them.
        rng = np.random.default_rng([self.cfg.seed, det.header.frame_id])
        clouds, rejected = fruit_clouds(
            frame.depth, frame.depth_scale_m, frame.intrinsics, det.instances, self.pre, rng
        )
        for r in rejected:
            self.metrics.reject_fruit(r.reason)
        if not clouds:
            self.report_drop(det.header, "no_valid_cloud", f"{len(rejected)} fruit(s) rejected")
            return
        self.publish(
            m.FruitClouds(
                header=self.stamp(det.header, recv_ns, m.FruitClouds.SCHEMA),
                clouds=clouds,
                rejected=rejected,
                n_detections=len(det.instances),
                T_base_camera=det.T_base_camera,
            )
        )
