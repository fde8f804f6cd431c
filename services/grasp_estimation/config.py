from __future__ import annotations

from dataclasses import dataclass, field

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
