"""Pure core of cloud processing: one Detections message (masks + the depth under each box) -> clouds and
rejections."""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m
from services.cloud_processing.preprocess import (
    PreprocessConfig,
    erode_mask,
    points_from_mask,
    preprocess_fruit,
)


def points_from_crops(
    mask: m.PackedMask,
    crop: m.DepthCrop,
    depth_scale_m: float,
    intr: m.CameraIntrinsics,
    erode_px: int = 0,
) -> np.ndarray:
    """The masked pixels' depth crop back-projected: (M, 3) float32 metres in the optical frame O.

    The mask's pixels outside the depth crop have no reading. The crop's offset moves the principal point
    (u_frame = u_crop + x0), so the points are those of the full frame. A distorted lens's pixels are
    undistorted before back-projection.
    """
    dh, dw = crop.depth.shape
    window = np.zeros((dh, dw), bool)  # the mask, in the depth crop's pixels
    mx0, my0 = mask.x0 - crop.x0, mask.y0 - crop.y0
    bits = mask.to_crop()
    r0, c0 = max(my0, 0), max(mx0, 0)
    r1, c1 = min(my0 + mask.height, dh), min(mx0 + mask.width, dw)
    if r1 > r0 and c1 > c0:
        window[r0:r1, c0:c1] = bits[r0 - my0 : r1 - my0, c0 - mx0 : c1 - mx0]
    window = erode_mask(window, erode_px)
    depth_mm = (
        crop.depth
        if depth_scale_m == 0.001
        else np.round(crop.depth.astype(np.float64) * depth_scale_m * 1000).astype(np.uint16)
    )
    return points_from_mask(
        window,
        depth_mm,
        intr.fx,
        intr.fy,
        intr.cx - crop.x0,  # distortion acts on normalised coordinates: a crop only moves the centre
        intr.cy - crop.y0,
        intr.distortion,
        intr.distortion_model,
    )


def fruit_clouds(
    det: m.Detections, cfg: PreprocessConfig, rng: np.random.Generator
) -> tuple[list[m.FruitCloud], list[m.RejectedFruit]]:
    """Every instance with a mask and a depth crop -> a cloud (metres, O), or a rejection with a reason.

    ``det.intrinsics`` must be set (recognition copies it from the Frame).
    """
    assert det.intrinsics is not None, "Detections without intrinsics"
    clouds, rejected = [], []
    for i, inst in enumerate(det.instances):
        if inst.mask is None or inst.mask.width == 0 or inst.mask.height == 0:
            rejected.append(m.RejectedFruit(detection_index=i, reason="empty_mask"))
            continue
        if inst.depth is None:
            rejected.append(m.RejectedFruit(detection_index=i, reason="no_depth"))
            continue
        pts = points_from_crops(inst.mask, inst.depth, det.depth_scale_m, det.intrinsics, cfg.mask_erode_px)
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
