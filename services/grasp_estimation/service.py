from __future__ import annotations

import logging

import numpy as np

from proto.v1 import keys
from proto.v1 import messages as m
from services.grasp_estimation.config import GraspEstimationConfig
from services.runtime.bus import Bus
from services.runtime.onnx_meta import pointnet_n_points
from services.runtime.service import Stage

log = logging.getLogger(__name__)


def grasps_from_estimate(clouds: list[m.FruitCloud], est, T_base_camera: np.ndarray | None) -> list[m.Grasp]:
    """One Grasp per cloud; ``T_base_grasp`` = T_base_camera @ T_camera_grasp when the mounting is known."""
    out = []
    for i, cloud in enumerate(clouds):
        T_cam = np.asarray(est.T_camera_grasp[i], np.float64)
        out.append(
            m.Grasp(
                detection_index=cloud.detection_index,
                centre_m=est.centre_m[i].astype(np.float32),
                radius_m=float(est.radius_m[i]) if np.isfinite(est.radius_m[i]) else 0.0,
                position_m=est.position_m[i].astype(np.float32),
                theta_rad=float(est.theta_rad[i]),
                phi_rad=float(est.phi_rad[i]),
                T_camera_grasp=T_cam,
                T_base_grasp=None if T_base_camera is None else T_base_camera @ T_cam,
                method=est.method,
                valid=bool(est.valid[i]),
                flags=[] if est.reason[i] is None else [est.reason[i]],
                score=float(cloud.score),
            )
        )
    return out


class GraspEstimation(Stage):
    name = "grasp_estimation"
    input_topic = keys.CLOUDS
    output_topic = keys.GRASPS

    def __init__(self, cfg: GraspEstimationConfig, bus: Bus | None = None, estimator=None) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.estimator = estimator

    def load(self) -> None:
        if self.estimator is None:
            from services.grasp_estimation.estimators import estimator_from_config

            self.estimator = estimator_from_config(self.cfg)
            log.info("grasp method %s (support check %s)", self.cfg.method, self.cfg.support.enabled)
        # Points per fruit: what the PointNet model takes (its metadata), for every method alike.
        self.n_points = getattr(self.estimator, "n_points", None) or pointnet_n_points()

    def process(self, msg: m.FruitClouds, recv_ns: int) -> None:
        clouds = [c for c in msg.clouds if c.points.shape[0] == self.n_points]
        for _ in range(len(msg.clouds) - len(clouds)):
            self.metrics.reject_fruit("bad_point_count")
        grasps: list[m.Grasp] = []
        if clouds:
            est = self.estimator.estimate(np.stack([c.points for c in clouds]).astype(np.float32))
            grasps = grasps_from_estimate(clouds, est, msg.T_base_camera)
            for g in grasps:
                for flag in g.flags:
                    self.metrics.reject_fruit(flag)
        # Always published, even empty: the pose consumer accounts for the frame by this message.
        self.publish(
            m.GraspPoses(
                header=self.stamp(msg.header, recv_ns, m.GraspPoses.SCHEMA),
                grasps=grasps,
                obstacle_points_m=msg.obstacle_points_m,  # the pose consumer's occupancy map
                T_base_camera=msg.T_base_camera,
            )
        )
