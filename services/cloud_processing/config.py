from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.config import CommonConfig


@dataclass
class CloudProcessingConfig:
    common: CommonConfig = field(default_factory=CommonConfig)
    outlier_factor: float = 2.0
    outlier_passes: int = 3
    voxel_size_m: float = 0.003
    n_points: int = 200
    min_points: int = 200
    depth_cache_frames: int = 16  # frames whose depth is kept waiting for their detections
    depth_wait_s: float = 0.5  # how long detections wait for their frame's depth
    seed: int = 0
