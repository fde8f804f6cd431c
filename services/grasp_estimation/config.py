from __future__ import annotations

from dataclasses import dataclass, field

from services.grasp_estimation.support import SupportConfig
from services.runtime.config import CommonConfig


@dataclass
class GraspEstimationConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    method: str = "pointnet"  # pointnet | ransac | hough
    model_path: str = ""  # empty: models/pointnet.onnx
    intra_op_threads: int = 1
    method_options: dict = field(
        default_factory=dict
    )  # fields of PointNetConfig / RansacConfig / HoughConfig
    # After the estimator: the sphere each cloud supports best and the mean of its inliers as the grasp
    # position (support.support_check; a mask that spills onto a neighbour or a leaf). enabled = false:
    # the estimator's output alone (the paper's: the cloud mean).
    support: SupportConfig = field(default_factory=SupportConfig)
