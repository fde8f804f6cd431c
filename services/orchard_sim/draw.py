"""Pictures of a SynthFrame: masks, boxes, true sphere outlines and grasp arrows over the colour image."""

from __future__ import annotations

import numpy as np

from services.runtime.geometry import approach_direction_optical

from .raycast import _window, ray_axes, sphere_depth
from .render import SynthFrame


def _palette(n: int) -> np.ndarray:
    import cv2

    hues = (np.arange(max(n, 1)) * 47) % 180
    hsv = np.stack([hues, np.full_like(hues, 220), np.full_like(hues, 255)], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def project(cam, p: np.ndarray) -> tuple[int, int]:
    p = np.asarray(p, np.float64)
    return round(float(cam.fx * p[0] / p[2] + cam.cx)), round(float(cam.fy * p[1] / p[2] + cam.cy))


def draw_frame(frame: SynthFrame, arrow_m: float = 0.12, labels: bool = True) -> np.ndarray:
    """(H, W, 3) uint8 RGB: instance masks tinted, visible boxes, sphere outlines (white), grasp arrows.

    The arrow runs from ``arrow_m`` in front of the grasp position (visible-part centre) to it, along
    the true approach direction; a head-on approach projects to a short arrow, so a ring marks the
    grasp position too.
    """
    import cv2

    cam = frame.camera
    img = frame.color.copy()
    pal = _palette(len(frame.apples))
    inst = frame.instance_ids
    m = inst > 0
    if m.any():
        tint = pal[(inst[m] - 1) % len(pal)].astype(np.float32)
        img[m] = (0.7 * img[m].astype(np.float32) + 0.3 * tint).astype(np.uint8)
        # Mask borders in the instance colour.
        edge = m & ((inst != np.roll(inst, 1, 0)) | (inst != np.roll(inst, 1, 1)))
        img[edge] = pal[(inst[edge] - 1) % len(pal)]
    dx, dy = ray_axes(cam)
    full = (0, 0, cam.width, cam.height)
    for i, a in enumerate(frame.apples):
        col = tuple(int(c) for c in pal[i % len(pal)])
        win = _window(a.centre_m - a.radius_m, a.centre_m + a.radius_m, cam, full)
        if win is not None:
            x0, y0, x1, y1 = win
            disc = np.isfinite(sphere_depth(dx[x0:x1][None, :], dy[y0:y1][:, None], a.centre_m, a.radius_m))
            contours, _ = cv2.findContours(disc.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, contours, -1, (255, 255, 255), 1, offset=(x0, y0))
        if a.n_visible_px == 0:
            continue
        bx0, by0, bx1, by1 = (int(v) for v in a.box_xyxy)
        cv2.rectangle(img, (bx0, by0), (bx1 - 1, by1 - 1), col, 1)
        d = approach_direction_optical(a.theta_rad, a.phi_rad)
        v = a.visible_centre_m
        start = project(cam, v - arrow_m * d)
        end = project(cam, v)
        cv2.arrowedLine(img, start, end, (255, 255, 0), 2, tipLength=0.3)
        cv2.circle(img, end, 3, (255, 255, 0), 1)
        if labels:
            txt = f"{i + 1} {np.degrees(a.theta_rad):+.0f}/{np.degrees(a.phi_rad):+.0f}"
            cv2.putText(img, txt, (bx0, max(by0 - 3, 9)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)
    return img


def depth_picture(depth_mm: np.ndarray, max_mm: int = 2500) -> np.ndarray:
    """(H, W, 3) uint8 RGB colour map of a depth image; no reading is black."""
    import cv2

    d = np.clip(depth_mm.astype(np.float32) / max_mm, 0, 1)
    rgb = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[depth_mm == 0] = 0
    return rgb


def frame_panel(frame: SynthFrame, with_depth: bool = True) -> np.ndarray:
    """Overlay picture, with the depth colour map beside it when with_depth."""
    over = draw_frame(frame)
    if not with_depth:
        return over
    return np.concatenate([over, depth_picture(frame.depth_mm)], axis=1)
