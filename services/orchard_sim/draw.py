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


def frame_panel(frame: SynthFrame, with_depth: bool = True, with_color: bool = False) -> np.ndarray:
    """Overlay picture; the plain colour image left of it when with_color, the depth map right when with_depth."""
    parts = [frame.color] if with_color else []
    parts.append(draw_frame(frame))
    if with_depth:
        parts.append(depth_picture(frame.depth_mm))
    return np.concatenate(parts, axis=1)


LABEL_RGB = {0: (90, 220, 90), 1: (255, 160, 40), 2: (255, 40, 40)}  # target, clutter, outlier


def draw_cloud(clouds: dict, i: int, cell_px: int = 220, half_m: float = 0.1) -> np.ndarray:
    """(cell_px, 2 * cell_px, 3) uint8 RGB: cloud i of a make_fruit_clouds set, front (x-y) and side (z-y).

    Points are drawn around the true centre (green target, orange clutter, red outliers); the white
    circle is the true sphere, the yellow arrow the true approach direction ending at the visible centre.
    """
    import cv2

    n = int(clouds["counts"][i])
    p = clouds["points"][i, :n].astype(np.float64) - clouds["centre"][i]
    lab = clouds["label"][i, :n] if "label" in clouds else np.zeros(n, np.int8)
    v = clouds["visible_centre"][i].astype(np.float64) - clouds["centre"][i]
    d = approach_direction_optical(float(clouds["theta"][i]), float(clouds["phi"][i]))
    r = float(clouds["radius"][i])
    s = cell_px / (2 * half_m)
    out = []
    for ax in (0, 2):  # horizontal axis: x (front view) or z (side view; camera on the left)
        img = np.full((cell_px, cell_px, 3), 24, np.uint8)
        u = np.round(cell_px / 2 + p[:, ax] * s).astype(int)
        w = np.round(cell_px / 2 + p[:, 1] * s).astype(int)
        ok = (u >= 0) & (u < cell_px) & (w >= 0) & (w < cell_px)
        for k, rgb in LABEL_RGB.items():
            m = ok & (lab == k)
            img[w[m], u[m]] = rgb
        cv2.circle(img, (cell_px // 2, cell_px // 2), round(r * s), (255, 255, 255), 1, cv2.LINE_AA)
        a = v - 0.06 * d
        pa = (round(cell_px / 2 + a[ax] * s), round(cell_px / 2 + a[1] * s))
        pv = (round(cell_px / 2 + v[ax] * s), round(cell_px / 2 + v[1] * s))
        cv2.arrowedLine(img, pa, pv, (255, 255, 0), 1, cv2.LINE_AA, tipLength=0.25)
        cv2.putText(
            img,
            "front x-y" if ax == 0 else "side z-y",
            (4, 12),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            (200, 200, 200),
            1,
            cv2.LINE_AA,
        )
        out.append(img)
    pic = np.concatenate(out, axis=1)
    cv2.line(pic, (cell_px, 0), (cell_px, cell_px - 1), (90, 90, 90), 1)
    return pic


def clouds_grid(sets: dict[str, dict], per_set: int = 3, cell_px: int = 180) -> np.ndarray:
    """One row per condition (name written on it), per_set clouds side by side."""
    import cv2

    rows = []
    for name, clouds in sets.items():
        cells = [draw_cloud(clouds, i, cell_px) for i in range(min(per_set, len(clouds["counts"])))]
        row = np.concatenate(cells, axis=1)
        cv2.putText(
            row, name, (4, cell_px - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
        cv2.line(row, (0, cell_px - 1), (row.shape[1] - 1, cell_px - 1), (120, 120, 120), 1)
        rows.append(row)
    return np.concatenate(rows, axis=0)
