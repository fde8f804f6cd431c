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
    # Erode each mask by this many px before back-projection (0 = the whole mask). A real sensor's rim pixels
    # sit behind the fruit's surface (the Kinect's outer 1-2 px: 1-4 mm, kinect_check's "rim") and inflate the
    # sphere; on the synthetic orchard 2 px costs 0.3 mm of bias and 5 % more rejected fruit (eval sizing).
    mask_erode_px: int = 0
    seed: int = 0
    # What the camera saw near each fruit goes on with the clouds (FruitClouds.obstacle_points_m, see
    # obstacles.py): within obstacle_near_m of a fruit's centre (its radius + the gripper's 8 cm
    # stand-off + a tilted approach's sweep), one point per obstacle_voxel_m voxel, at most
    # obstacle_max_points (12 bytes each). 0 near: none sent.
    obstacle_near_m: float = 0.2
    obstacle_voxel_m: float = 0.01
    obstacle_max_points: int = 6000
