from __future__ import annotations

import logging

import numpy as np

from proto.v1 import keys
from proto.v1 import messages as m
from services.cloud_processing.config import CloudProcessingConfig
from services.cloud_processing.core import fruit_clouds
from services.cloud_processing.obstacles import obstacle_points
from services.cloud_processing.preprocess import PreprocessConfig
from services.runtime.bus import Bus
from services.runtime.onnx_meta import pointnet_n_points
from services.runtime.service import Stage

log = logging.getLogger(__name__)


class CloudProcessing(Stage):
    name = "cloud_processing"
    input_topic = keys.DETECTIONS
    output_topic = keys.CLOUDS

    def __init__(self, cfg: CloudProcessingConfig, bus: Bus | None = None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.pre = PreprocessConfig(
            outlier_factor=cfg.outlier_factor,
            outlier_passes=cfg.outlier_passes,
            voxel_size_m=cfg.voxel_size_m,
            n_points=cfg.n_points or pointnet_n_points(),
            min_points=cfg.min_points,
            mask_erode_px=cfg.mask_erode_px,
        )

    def load(self) -> None:
        import open3d  # noqa: F401  (import once at start-up, not on the first frame)

    def process(self, det: m.Detections, recv_ns: int) -> None:
        if det.intrinsics is None:
            self.report_drop(det.header, "no_depth", "detections carry no intrinsics and depth crops")
            return
        # Seeded per frame: a frame's points (and so its grasps) do not depend on which frames came before
        # or which worker took it, so re-processing a recording reproduces them.
        rng = np.random.default_rng([self.cfg.seed, det.header.frame_id])
        clouds, rejected = fruit_clouds(det, self.pre, rng)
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
                obstacle_points_m=obstacle_points(
                    det,
                    np.stack([c.centre_m for c in clouds]),
                    self.cfg.obstacle_near_m,
                    self.cfg.obstacle_voxel_m,
                    self.cfg.obstacle_max_points,
                ),
            )
        )
