"""Pure core of cloud processing: one frame's depth + detections -> clouds and rejections."""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m
from services.cloud_processing.preprocess import PreprocessConfig, points_from_mask, preprocess_fruit


def fruit_clouds(
    depth: np.ndarray,
    depth_scale_m: float,
    intr: m.CameraIntrinsics,
    instances: list[m.Instance],
    cfg: PreprocessConfig,
    rng: np.random.Generator,
) -> tuple[list[m.FruitCloud], list[m.RejectedFruit]]:
    """depth (H, W) uint16 in units of ``depth_scale_m``; masks from ``instances`` -> clouds in metres, O."""
    h, w = depth.shape
    depth_mm = (
        depth
        if depth_scale_m == 0.001
        else np.round(depth.astype(np.float64) * depth_scale_m * 1000).astype(np.uint16)
    )
    clouds, rejected = [], []
    for i, inst in enumerate(instances):
        mask = inst.mask.to_full(h, w) if inst.mask is not None else None
        if mask is None or not mask.any():
            rejected.append(m.RejectedFruit(detection_index=i, reason="empty_mask"))
            continue
        pts = points_from_mask(mask, depth_mm, intr.fx, intr.fy, intr.cx, intr.cy)
        res = preprocess_fruit(pts, cfg, rng)
        if res.points is None:
            rejected.append(m.RejectedFruit(detection_index=i, reason=res.reject_reason or "rejected"))
            continue
        clouds.append(
            m.FruitCloud(
                detection_index=i,
                points=res.points.astype(np.float32),
                centre_m=res.centre.astype(np.float32),
                n_raw=res.n_raw,
                n_filtered=res.n_filtered,
                n_voxel=res.n_voxel,
                box_xyxy=inst.box_xyxy.astype(np.float32),
                score=inst.score,
            )
        )
    return clouds, rejected
