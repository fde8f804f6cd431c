"""The monitor's picture: detections and grasps of one frame drawn over its colour image."""

from __future__ import annotations

import numpy as np

from proto.v1 import messages as m


def _project(intr: m.CameraIntrinsics, p: np.ndarray) -> tuple[int, int]:
    z = max(float(p[2]), 1e-6)
    return round(intr.fx * float(p[0]) / z + intr.cx), round(intr.fy * float(p[1]) / z + intr.cy)


def draw_overlay(
    frame: m.Frame, det: m.Detections | None, poses: m.GraspPoses | None, arrow_m: float = 0.08
) -> np.ndarray:
    """(H, W, 3) uint8 RGB: masks tinted, boxes, sphere outlines (white), grasp arrows (yellow).

    The arrow ends at the grasp position and comes in along the gripper's approach axis (x of
    ``T_camera_grasp``), ``arrow_m`` long.
    """
    import cv2

    img = np.ascontiguousarray(frame.color).copy()
    h, w = img.shape[:2]
    intr = frame.intrinsics
    instances = det.instances if det is not None else []
    hues = (np.arange(max(len(instances), 1)) * 47) % 180
    hsv = np.stack([hues, np.full_like(hues, 220), np.full_like(hues, 255)], -1).astype(np.uint8)
    palette = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]
    for i, inst in enumerate(instances):
        col = palette[i % len(palette)]
        if inst.mask is not None and inst.mask.width and inst.mask.height:
            mask = inst.mask.to_full(h, w)
            img[mask] = (0.6 * img[mask] + 0.4 * col).astype(np.uint8)
        x0, y0, x1, y1 = (round(float(v)) for v in inst.box_xyxy)
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), tuple(int(c) for c in col), 2)
        cv2.putText(
            img, f"{inst.score:.2f}", (x0, max(y0 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1
        )
    for g in poses.grasps if poses is not None else []:
        c = np.asarray(g.centre_m, float)
        if c[2] <= 0:
            continue
        radius_px = max(1, round(intr.fx * g.radius_m / c[2]))
        cv2.circle(
            img, _project(intr, c), radius_px, (255, 255, 255) if g.valid else (255, 80, 80), 1, cv2.LINE_AA
        )
        p = np.asarray(g.position_m, float)
        d = np.asarray(g.T_camera_grasp, float)[:3, 0]
        start, end = _project(intr, p - arrow_m * d), _project(intr, p)
        cv2.arrowedLine(img, start, end, (255, 255, 0), 2, tipLength=0.3)
        cv2.circle(img, end, 3, (255, 255, 0), 1)
    return img


def encode_jpeg(rgb: np.ndarray, quality: int = 80) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
