from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.config import CommonConfig


@dataclass
class CloudProcessingConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    outlier_factor: float = 2.0
    outlier_passes: int = 3
    voxel_size_m: float = 0.003
    n_points: int = 0  # points per cloud; 0: the PointNet model's metadata n_points (models/pointnet.onnx)
    min_points: int = 200
    seed: int = 0
