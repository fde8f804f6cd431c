"""Pure core of cloud processing: one Detections message (masks + the depth under each box) -> clouds and
rejections."""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m
from services.cloud_processing.preprocess import (
    PreprocessConfig,
    erode_mask,
    preprocess_groups,
    undistorted_normalised,
)


def mask_pixels(mask: m.PackedMask, crop: m.DepthCrop, erode_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The masked pixels with a depth reading: (flat indices into the depth crop, depth values (raw units)).

    The mask's pixels outside the depth crop have no reading."""
    dh, dw = crop.depth.shape
    window = np.zeros((dh, dw), bool)  # the mask, in the depth crop's pixels
    mx0, my0 = mask.x0 - crop.x0, mask.y0 - crop.y0
    bits = mask.to_crop()
    r0, c0 = max(my0, 0), max(mx0, 0)
    r1, c1 = min(my0 + mask.height, dh), min(mx0 + mask.width, dw)
    if r1 > r0 and c1 > c0:
        window[r0:r1, c0:c1] = bits[r0 - my0 : r1 - my0, c0 - mx0 : c1 - mx0]
    window = erode_mask(window, erode_px)
    flat = np.flatnonzero(window.reshape(-1) & (crop.depth.reshape(-1) > 0))
    return flat, crop.depth.reshape(-1)[flat]


def backproject(
    u: np.ndarray, v: np.ndarray, depth: np.ndarray, depth_scale_m: float, intr: m.CameraIntrinsics
) -> np.ndarray:
    """Frame pixels (M,) with their depth readings -> (M, 3) float32 metres in the optical frame O, in one
    call for all fruit (``preprocess.points_from_mask``'s arithmetic; a distorted lens undistorted first)."""
    depth_mm = (
        depth
        if depth_scale_m == 0.001
        else np.round(depth.astype(np.float64) * depth_scale_m * 1000).astype(np.uint16)
    )
    z = depth_mm.astype(np.float32) * np.float32(0.001)
    if intr.distortion is not None and np.any(np.asarray(intr.distortion) != 0):
        xn, yn = undistorted_normalised(
            u, v, intr.fx, intr.fy, intr.cx, intr.cy, intr.distortion, intr.distortion_model
        )
        return np.stack([xn * z, yn * z, z], axis=1).astype(np.float32)
    x = (u.astype(np.float32) - np.float32(intr.cx)) * z / np.float32(intr.fx)
    y = (v.astype(np.float32) - np.float32(intr.cy)) * z / np.float32(intr.fy)
    return np.stack([x, y, z], axis=1).astype(np.float32, copy=False)


def fruit_clouds(
    det: m.Detections, cfg: PreprocessConfig, rng: np.random.Generator
) -> tuple[list[m.FruitCloud], list[m.RejectedFruit]]:
    """Every instance with a mask and a depth crop -> a cloud (metres, O), or a rejection with a reason.

    The pixels of all instances are gathered, back-projected and pre-processed together
    (``preprocess_groups``): the work per frame is a few numpy passes, whatever the fruit count.
    ``det.intrinsics`` must be set (recognition copies it from the Frame).
    """
    assert det.intrinsics is not None, "Detections without intrinsics"
    rejected, rows, us, vs, depths, labels = [], [], [], [], [], []
    for i, inst in enumerate(det.instances):
        if inst.mask is None or inst.mask.width == 0 or inst.mask.height == 0:
            rejected.append(m.RejectedFruit(detection_index=i, reason="empty_mask"))
            continue
        if inst.depth is None:
            rejected.append(m.RejectedFruit(detection_index=i, reason="no_depth"))
            continue
        flat, depth = mask_pixels(inst.mask, inst.depth, cfg.mask_erode_px)
        v, u = np.divmod(flat, inst.depth.depth.shape[1])
        us.append(u + inst.depth.x0)
        vs.append(v + inst.depth.y0)
        depths.append(depth)
        labels.append(np.full(len(flat), len(rows), np.int64))
        rows.append(i)
    if not rows:
        return [], rejected
    pts = backproject(
        np.concatenate(us), np.concatenate(vs), np.concatenate(depths), det.depth_scale_m, det.intrinsics
    )
    results = preprocess_groups(pts, np.concatenate(labels), len(rows), cfg, rng)
    clouds = []
    for i, res in zip(rows, results):
        inst = det.instances[i]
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
    rejected.sort(key=lambda r: r.detection_index)
    return clouds, rejected
